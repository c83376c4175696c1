"""Jacquard (stub: not written yet)."""

RGB_SUFFIX, GRASPS_SUFFIX = "_RGB.png", "_grasps.txt"


def from_jacquard(rows):
    raise NotImplementedError


def to_jacquard(grasps):
    raise NotImplementedError


def read_grasps(path, image_size=None):
    raise NotImplementedError


def write_grasps(path, grasps):
    raise NotImplementedError
