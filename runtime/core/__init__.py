"""The torch-free core every other package may import: facts, the ONNX contract, resizing, frame vectors,
detection post-processing, intrinsics, parity and drift metrics, atomic writes and input validation.

It imports nothing of `runtime`'s application modules, `calib`, `export` or `sharp_ref` (a test proves it),
so the exporter, the reference, training and the runtime all stand on the same definitions.
"""
