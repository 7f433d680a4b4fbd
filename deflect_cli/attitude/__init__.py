"""IMU attitude stages: raw gyro + accelerometer samples to orientations in a gravity-aligned
world frame (z up, arbitrary yaw)."""
