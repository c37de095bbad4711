"""Planners without a trained model that sit behind the same /plan contract as APIVOT (seed §4.1, appendix C)."""
