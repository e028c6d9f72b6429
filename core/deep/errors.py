"""Errors of the deep-feature package."""

BUILD_COMMAND = "make models  (or: python -m core.deep.build --out models)"


class ModelFileError(RuntimeError):
    """A backbone's spec or .onnx file is missing, corrupt or does not match its checksum.

    The message always names the command that builds the offline models.
    """

    def __init__(self, problem: str):
        super().__init__(f"{problem}; build the deep-feature models with `{BUILD_COMMAND}`")
        self.problem = problem
