"""ONNX ModelProto bytes encoded by hand, for the runtime's own one-node helper graphs.

The runtime builds a couple of tiny graphs itself (the GEMM-peak MatMul, the NMS kernel); encoding a
dozen protobuf fields here keeps the `onnx` package off an edge install.
"""

from __future__ import annotations

FLOAT = 1  # onnx.TensorProto.FLOAT
INT64 = 7  # onnx.TensorProto.INT64


def varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def field(number: int, payload: bytes | int) -> bytes:
    if isinstance(payload, int):
        return varint(number << 3) + varint(payload)  # wire type 0: varint
    return varint(number << 3 | 2) + varint(len(payload)) + payload  # wire type 2: length-delimited


def value_info(name: str, elem_type: int, shape: tuple[int | str, ...]) -> bytes:
    """ValueInfoProto: a tensor of `elem_type`; int dims are fixed, str dims symbolic."""
    dims = b"".join(field(1, field(1, d) if isinstance(d, int) else field(2, d.encode())) for d in shape)
    tensor = field(1, elem_type) + field(2, dims)  # TypeProto.Tensor { elem_type, shape { dim } }
    return field(1, name.encode()) + field(2, field(1, tensor))  # ValueInfoProto { name, type }


def node(op_type: str, inputs: tuple[str, ...], outputs: tuple[str, ...]) -> bytes:
    """NodeProto without attributes."""
    return (b"".join(field(1, i.encode()) for i in inputs) + b"".join(field(2, o.encode()) for o in outputs)
            + field(4, op_type.encode()))


def model(nodes: list[bytes], name: str, inputs: list[bytes], outputs: list[bytes], opset: int = 17,
          ir_version: int = 8) -> bytes:
    """ModelProto { ir_version, opset_import, graph { node, name, input, output } }."""
    graph = (b"".join(field(1, n) for n in nodes) + field(2, name.encode())
             + b"".join(field(11, i) for i in inputs) + b"".join(field(12, o) for o in outputs))
    return field(1, ir_version) + field(8, field(1, b"") + field(2, opset)) + field(7, graph)
