"""rrte: reproduce laser-through-sugar-water experiments with the refractive radiative transfer equation.

Stages (each a module, each a ``rrte`` subcommand): ``medium`` and ``sucrose`` describe the tank's
index field, ``tracer`` and ``stratified`` trace curved rays through it, and the later stages
simulate images, extract beam centerlines, and fit the diffusion profile.
"""

__version__ = "0.1.0"
