"""Rightmost roots: spectral collocation, Newton polish, the retarded and neutral drivers."""
