"""Numerics with no physics in them: finite differences and Newton with continuation."""
