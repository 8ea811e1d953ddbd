"""Frames, units, NOCS, boxes, camera convention and keypoint order: defined here once, imported everywhere."""
