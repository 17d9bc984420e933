"""Shipped world files (TOML), loaded by name with ``hal.sim.world.load_world("warehouse-4")``."""
