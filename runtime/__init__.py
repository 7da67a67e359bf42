"""Torch-free onnxruntime pipeline: numpy, opencv and onnxruntime only."""


def package_version() -> str:
    """The installed sharp-edge version, for reports and metadata ("unknown" when run from a bare checkout)."""
    try:
        from importlib.metadata import version

        return version("sharp-edge")
    except Exception:  # PackageNotFoundError, or a broken installation's metadata
        return "unknown"
