"""Analysis of simulated images: realism measures β and fractal dimension (:mod:`.realism`)."""
