"""SPH fluid simulation on the GPU with a NumPy reference backend.

After Shapovalova & Forsyuk, "Modelling fluid behaviour with SPH on graphics adapters" (2012).
"""

__version__ = "0.1.0"
