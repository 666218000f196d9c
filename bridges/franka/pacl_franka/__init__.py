"""pacl's bridge to a Franka Panda / FR3: the robot protocol served next to the arm
(`bridge.FrankaRobot`), driving it through franky (`franky_controller`) behind the `Controller`
interface (`control`), with its own safety limits (`safety`), cameras (`cameras`),
teleoperation (`teleop`) and operator keys (`operator`). README.md says how to run it."""
