"""Camera capture and AprilTag detection."""
