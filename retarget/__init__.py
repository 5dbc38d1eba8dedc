"""Retargeting's torch-free geometry: cameras and their calibration, and where the demo's object and destination
are now with how sure that is (retarget/localize.py). The demo's path is moved by model/retarget.py, on the model's
tensors; the server wires both per session (server/retargeting.py)."""
