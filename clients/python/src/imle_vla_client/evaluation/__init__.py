"""Evaluation loops in the shape of openpi's DROID and LIBERO examples, pointed at IMLE-VLA."""
