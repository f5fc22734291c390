"""The runtime: read -> update -> write on absolute deadlines, and the rig's bus I/O.

It knows no equation: the controller (rigctl.control) computes, the rig interface moves
frames, and the loop owns time and safety.
"""
