"""Simulator adapters (Meta-World by default, LIBERO optional), expert demonstrations and perturbations."""
