"""Named errors, one family per subsystem. Messages say "expected X, got Y"."""


class FleetError(Exception):
    """Base of every error this project raises on purpose."""


class ReportDecodeError(FleetError):
    """A payload is not a valid report / status / alert."""


class KeyExprError(FleetError):
    """A uav id or key expression is not valid."""


class ConfigError(FleetError):
    """A configuration value or file is not valid."""


class LabelFormatError(FleetError):
    """A label file line is malformed (the message names file and line)."""


class DataSetError(FleetError):
    """A data set directory is missing parts or is inconsistent."""


class WeightsError(FleetError):
    """Model weights are missing or do not fit the model."""


class SourceError(FleetError):
    """A frame source (camera, video, folder, synthetic) cannot be opened or read."""


class TelemetryError(FleetError):
    """MAVLink telemetry cannot be opened or is invalid."""


class GeoError(FleetError):
    """A pixel cannot be mapped to the ground (e.g. the ray points above the horizon)."""
