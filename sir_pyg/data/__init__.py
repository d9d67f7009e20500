"""Observations, scene-graph transforms and demo datasets."""
