"""Errors of the deep-feature package.

Both are TrackerErrors: to a tracker user a deep preset whose model is absent is a configuration
problem of the installation (the service reports it as such), not a crash.
"""

from core.errors import TrackerError

BUILD_COMMAND = "make models  (or: python -m core.deep.build --out models)"


class ModelFileError(TrackerError, RuntimeError):
    """A backbone's spec or .onnx file is missing, corrupt or does not match its checksum.

    The message always names the command that builds the offline models.
    """

    def __init__(self, problem: str):
        super().__init__(f"{problem}; build the deep-feature models with `{BUILD_COMMAND}`")
        self.problem = problem


class DeepConfigError(TrackerError, ValueError):
    """The config asks a backbone for something its spec does not have (e.g. an unknown layer)."""
