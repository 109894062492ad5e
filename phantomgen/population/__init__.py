"""Virtual-patient cohorts: a TOML spec, one dask task per patient, a manifest and a report.

The top layer of phantomgen (above :mod:`phantomgen.pipeline` and
:mod:`phantomgen.analysis`): each patient is one :func:`phantomgen.pipeline.run.run` per
acquisition plus the realism analysis of its DM.
"""
