"""Boxes, viewpoints and cameras: the one geometric convention everything else uses."""
