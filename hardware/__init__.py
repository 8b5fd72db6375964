"""The physical world behind small interfaces: robot, joystick, frame sources, and the simulator that stands in for them."""
