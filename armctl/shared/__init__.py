"""armctl's pure core: arm model, kinematics, trajectory maths, message schemas and key expressions."""
