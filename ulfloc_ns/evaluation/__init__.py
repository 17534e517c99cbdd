"""Pose errors, recalls, pose files and plots."""
