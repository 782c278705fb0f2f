"""Episodes: the engine that steps them, the policies that drive it, and rewards."""
