"""Generates the gRPC stubs of bridge-ope's API (the `ope.v1` package) from `proto/` with grpcio-tools.

    python clients/python/generate.py            # into clients/python (next to bridge_ope)
    python clients/python/generate.py --out DIR  # elsewhere, e.g. a build or test folder

The stubs are generated rather than checked in, so that they always match `proto/` and the
protobuf runtime installed beside them.
"""

import argparse
import pathlib
import sys

from grpc_tools import protoc

HERE = pathlib.Path(__file__).resolve().parent
PROTO_ROOT = HERE.parent.parent / "proto"


def generate(out: pathlib.Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    protos = sorted(str(p.relative_to(PROTO_ROOT)) for p in (PROTO_ROOT / "ope" / "v1").glob("*.proto"))
    include = pathlib.Path(protoc.__file__).parent / "_proto"  # google/protobuf/*.proto
    args = ["protoc", f"-I{PROTO_ROOT}", f"-I{include}", f"--python_out={out}", f"--grpc_python_out={out}", *protos]
    if protoc.main(args) != 0:
        sys.exit(f"protoc failed on {protos}")
    for package in (out / "ope", out / "ope" / "v1"):
        (package / "__init__.py").touch()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=HERE, help="folder to write the ope/ package into")
    generate(parser.parse_args().out)
