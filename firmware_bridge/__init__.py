"""CAN bridge to the HASTA robot (built in a later issue)."""
