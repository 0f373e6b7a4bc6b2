"""Devices: where hand positions come from and where forces go.

``ws_protocol`` is the ``/ws/device`` websocket protocol (simulated clients, remote
devices); ``serial_protocol``, ``device_config`` and ``serial_device`` are the USB-serial
adapter for hobby and research hardware (Haply-style binary frames, Hapkit-style text).
The engine knows nothing of devices; these adapters feed it samples and take its forces.
"""
