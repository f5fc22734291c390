"""The HST test rig, emulated: the nonlinear plant and its nodes on the bus."""
