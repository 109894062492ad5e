"""Pipelines that join the stages: ``phantomgen run`` (:mod:`.run`) and the compression-model
comparison (:mod:`.compare`)."""
