"""slicejax: adaptive slices for acquisition of anisotropic BRDF (Vavra & Filip 2017)."""

__version__ = "0.1.0"
