"""Rigorous counts: argument-principle walks and the certificate of rightmost roots and NU."""
