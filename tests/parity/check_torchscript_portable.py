"""Check that an exported TorchScript file can run on a GPU: every operator of its graph has a
kernel for PyTorch's CUDA backend, and no constant pins a tensor to a device.

    .venv/bin/python tests/parity/check_torchscript_portable.py MODEL.pt

A trace records the operators the network ran. An operator with only a CPU kernel (such as
`aten::_add_relu_`) fails on CUDA inputs, and a device constant (`device=cpu` recorded by
`torch.arange(n, device=...)` or `torch.empty(..., device=...)`) makes its tensor on that device
wherever the file runs. The dispatcher's own table answers the first question
(`torch._C._dispatch_has_computed_kernel_for_dispatch_key`, which also counts composite
operators that decompose into ops with CUDA kernels); the graph's constants answer the second.
Prints the operators counted and every problem; exit 1 when there is one.
"""

import collections
import sys

import torch


def nodes(block):
    for node in block.nodes():
        yield node
        for inner in node.blocks():
            yield from nodes(inner)


def operator_name(node):
    schema = torch._C.parse_schema(node.schema())
    return f"{schema.name}.{schema.overload_name}" if schema.overload_name else schema.name


def main(argv):
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    model = torch.jit.load(argv[1], map_location="cpu")
    graph = model.inlined_graph
    ops = collections.Counter()
    problems = []
    for node in nodes(graph):
        kind = node.kind()
        if kind == "prim::Constant":
            out = node.output()
            if isinstance(out.type(), torch._C.DeviceObjType):
                problems.append(f"device constant {out.toIValue()!s}: {node}".strip())
            continue
        if not kind.startswith("aten::"):
            continue
        name = operator_name(node)
        ops[name] += 1
        if not torch._C._dispatch_has_computed_kernel_for_dispatch_key(name, "CUDA"):
            problems.append(f"{name} has no CUDA kernel ({ops[name]}x so far)")
    print(f"{sum(ops.values())} operator calls, {len(ops)} operators: " +
          ", ".join(f"{k} x{v}" for k, v in sorted(ops.items())))
    for p in problems:
        print(f"problem: {p}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
