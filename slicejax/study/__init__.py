"""Studies: ``python -m slicejax.study placement|stability|compare|bench``."""
