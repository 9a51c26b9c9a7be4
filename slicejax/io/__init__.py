"""File formats and configuration at the edge of the pure core (TOML, HDF5, measured data)."""
