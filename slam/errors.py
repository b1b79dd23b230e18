"""The exception family of semslam: one base, one subclass per kind of failure.

The CLI turns any ``SemslamError`` into one line on stderr and a non-zero exit.
"""


class SemslamError(Exception):
    """Base of every error semslam raises on purpose."""


class DatasetError(SemslamError):
    """A dataset path, file, calibration or image is missing, unreadable or inconsistent."""


class ConfigError(SemslamError):
    """A configuration file or value does not parse or is out of range."""


class DepthError(SemslamError):
    """A depth source cannot deliver depth (missing weights, no stereo pair, ...)."""


class TrackingLost(SemslamError):
    """The frontend could not estimate a pose and could not recover."""


class EvaluationError(SemslamError):
    """Trajectories cannot be evaluated (missing files, too few poses, no association)."""


class PoseGraphError(SemslamError):
    """The pose graph cannot be built, solved, read or written (unknown keyframe, bad g2o file, ...)."""


class DetectorError(SemslamError):
    """An object detector cannot be built or run (unknown name, missing weights, bad model file)."""


class ExportError(SemslamError):
    """A results folder cannot be exported (missing files, unknown format, unreadable map)."""


class OutputError(SemslamError):
    """A results folder, output file or viewer recording cannot be created or written (read-only, full, not a folder)."""


class WeightsError(SemslamError):
    """Pretrained weights are unknown, missing offline, fail their checksum, or cannot be downloaded."""


class MapError(SemslamError):
    """A saved map cannot be read (truncated, not a semslam map, a newer schema) or does not fit the run."""
