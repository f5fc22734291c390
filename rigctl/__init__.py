"""rigctl: HIL runtime for SDRE PI torque control of a hydrostatic transmission over CAN."""
