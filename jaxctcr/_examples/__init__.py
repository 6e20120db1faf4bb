"""Built-in systems: the paper's cart-pendulum rig, a vehicle platoon, the catalog of names."""
