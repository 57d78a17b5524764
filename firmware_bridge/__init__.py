"""The CAN bridge to the HASTA robot: the hopping controller that runs on the Pi, the robot's CAN
protocol, the tendon motor through moteus, safety, logging, and a simulated robot on the same bus
(``firmware_bridge.sim``). See docs/firmware-bridge.md."""
