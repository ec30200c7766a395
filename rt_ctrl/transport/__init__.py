"""Transports between the controller and the plant: in-process, Zenoh, CAN (see base.py)."""
