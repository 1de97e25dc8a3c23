"""The committed protobuf module is current with schemas/dronekt.proto."""

import subprocess
import sys
from pathlib import Path

from google.protobuf import descriptor_pb2

from dronekt.schemas import dronekt_pb2

SCHEMAS = Path(__file__).resolve().parent.parent / "schemas"


def test_generated_module_matches_the_proto(tmp_path):
    out = tmp_path / "set.pb"
    subprocess.run([sys.executable, "-m", "grpc_tools.protoc", f"-I{SCHEMAS}", f"--descriptor_set_out={out}",
                    "dronekt.proto"], check=True)
    fresh = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes()).file[0]
    for message in fresh.message_type:  # protoc adds json names to descriptor sets, not to modules
        for field in message.field:
            field.ClearField("json_name")
    committed = descriptor_pb2.FileDescriptorProto.FromString(dronekt_pb2.DESCRIPTOR.serialized_pb)
    assert fresh == committed, "schemas/dronekt_pb2.py is stale: run `make schemas`"
