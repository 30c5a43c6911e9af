"""Input bridges: a robot's own sensors turned into the wire types the simulator publishes."""
