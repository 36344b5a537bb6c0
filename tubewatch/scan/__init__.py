"""One scan: its data types, its assembly from scan lines and odometry, the mover's stream
protocol and the cutting of a stream into tube segments."""
