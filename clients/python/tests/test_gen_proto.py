import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "gen_proto.py"


def test_checked_in_stubs_are_current() -> None:
    pytest.importorskip("grpc_tools", reason="grpcio-tools is needed to regenerate the stubs")
    r = subprocess.run([sys.executable, str(SCRIPT), "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_stubs_import_and_match_the_proto() -> None:
    from imle_vla_client._proto.imle_vla.v1 import policy_pb2, policy_pb2_grpc

    svc = policy_pb2.DESCRIPTOR.services_by_name["PolicyService"]
    assert {m.name for m in svc.methods} == {"Infer", "InferOnce", "GetMetadata"}
    assert hasattr(policy_pb2_grpc, "PolicyServiceStub")
