"""Coarse 2D-3D pose, render-and-match refinement with LGCV, and the query loop."""
