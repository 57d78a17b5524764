"""Ground-emulator calibration and system identification for HASTA."""
