"""X-ray imaging: the L-buffer projector (:mod:`.project`), materials, spectra, the detector,
system presets, the imaging chain (:mod:`.imaging`), dosimetry and image writers."""
