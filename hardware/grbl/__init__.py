"""The GRBL 1.1 robot: wire protocol, settings, serial driver, and a fake board on a pty."""
