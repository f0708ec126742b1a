"""``rrte fit`` and ``rrte sample``: the forward model, priors, the track likelihood, nlopt MAP, emcee."""
