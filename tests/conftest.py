"""Shared pytest configuration."""

import os

# pymavlink picks its protocol version at import time: force MAVLink 2 before anything imports it.
os.environ.setdefault("MAVLINK20", "1")
