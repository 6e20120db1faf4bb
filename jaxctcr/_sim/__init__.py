"""Time-domain simulation: the rig's nonlinear sampled loop and any linear delay system."""
