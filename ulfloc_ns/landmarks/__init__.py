"""Landmark map: Keypoint-Consensus sampling, Geometry-Weighted Feature Fusion, the landmark file."""
