"""Dataparsers for the paper's benchmarks and for any posed COLMAP scene, in the dataset's own frame."""
