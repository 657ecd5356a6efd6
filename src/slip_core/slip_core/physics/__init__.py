"""Physics of the SLIP: parameters, failure codes, the exact step map, the reference integrator, gaits."""
