"""`contextflow-serve`: the websocket inference server (sessions, demo cache, batching, limits, metrics)."""

from .config import ServerConfig

__all__ = ["ServerConfig"]
