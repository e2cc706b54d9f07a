"""The MAVSDK adapter to PX4."""
