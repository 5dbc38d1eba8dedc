"""Simulator clients: LIBERO and ALOHA drivers, scripted experts, contextflow-collect and contextflow-eval."""
