"""pacl's bridge to robosuite 1.5.2: robomimic's tasks (Lift, PickPlaceCan, NutAssemblySquare,
TwoArmTransport, ToolHang) served through the robot protocol (`bridge.RobosuiteRobot`), one
environment per process. README.md says how to run it."""
