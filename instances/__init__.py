"""The suite's instance files, shipped as package data: the fixed validation and test sets,
the held-out generalization families, the phantom patients and the generator's pool. No code."""
