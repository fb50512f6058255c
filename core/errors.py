"""The typed error hierarchy. Each error also matches the closest builtin, so callers that
only know Python's exceptions still catch them (``except TimeoutError`` catches a device
timeout)."""

from __future__ import annotations


class PdlorError(Exception):
    """Base of every pdlor error."""


class NotConnectedError(PdlorError, ConnectionError):
    """The device or peer is not connected (never was, or went away)."""


class DeviceTimeoutError(PdlorError, TimeoutError):
    """A device or peer did not answer within its deadline."""


class ProtocolError(PdlorError, ValueError):
    """Bytes on a wire did not follow the protocol (malformed, truncated, wrong version)."""


class LimitViolation(PdlorError, ValueError):
    """A value is NaN, infinite, the wrong shape or outside its configured limit."""


class SafetyStop(PdlorError, RuntimeError):
    """The robot is in a protective or emergency stop; commands are refused until reset."""


class LifecycleError(PdlorError, RuntimeError):
    """An operation is not allowed in the device's current lifecycle state."""


class ConfigError(PdlorError, ValueError):
    """A configuration file or value is invalid (unknown key, wrong type, missing value)."""


class DeviceNotAvailableError(PdlorError, ImportError):
    """A backend's vendor SDK or extra is not installed."""
