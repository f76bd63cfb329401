"""The deploy runtime: the policy server and its wire protocol, the robot side's client."""
