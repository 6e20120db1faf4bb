"""The characteristic function: quasi-polynomials, real-coefficient forms, the matrix path."""
