"""Subjects: synthetic anatomy (:mod:`.synth`), breast CT simulation (:mod:`.ctsim`) and reading
(:mod:`.ctvolume`), the seed's segmentation (:mod:`.segment`) and label volume → surfaces
(:mod:`.surfaces`)."""
