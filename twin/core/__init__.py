"""The core: the plant (MJCF, worm-gear mesh), the scenario, the steppable twin and its closed loop."""
