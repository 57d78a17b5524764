"""The simulated robot: physics seam, node and moteus emulations, faults, the sim backend."""
