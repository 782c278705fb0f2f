"""Datasets on disk: building SynthGeo, reading, validating and summarizing the layout."""
