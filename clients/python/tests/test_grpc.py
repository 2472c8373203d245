"""The `[grpc]` extra: `unidwm_client.grpc.GrpcClient` against the real server's
`unidwm.v1.WorldModel`, answering what the HTTP client answers."""

from importlib import metadata

import numpy as np
import pytest

from unidwm_client import UniDWMError
from unidwm_client.grpc import GrpcClient, UniDWMGrpcError

H, W = 128, 224  # the sim sequence's frames: maps and predicted frames come at their size


def test_the_package_declares_the_grpc_extra():
    dist = metadata.metadata("unidwm-client")
    assert "grpc" in (dist.get_all("Provides-Extra") or [])
    needs = [r for r in (dist.get_all("Requires-Dist") or []) if 'extra == "grpc"' in r]
    assert any(r.startswith("grpcio") for r in needs), needs
    assert any(r.startswith("protobuf") for r in needs), needs


@pytest.fixture(scope="module")
def grpc_client(server):
    with GrpcClient(server.grpc) as c:
        yield c


def test_plan_reconstruct_predict_match_http(grpc_client, client, sequence):
    frames, ego = sequence["frames"], sequence["meta"]["ego"]
    over_http = client.plan(frames, ego=ego, command="left", seed=4)
    over_grpc = grpc_client.plan(frames, ego=ego, command="left", seed=4)
    assert over_grpc.shape == (8, 3) and over_grpc.interval_s == over_http.interval_s
    np.testing.assert_allclose(over_grpc, over_http, atol=1e-5)
    rec = grpc_client.reconstruct(frames[-2:])
    assert rec["depth"].shape == (2, H, W) and rec["points"].shape == (2, H, W, 3)
    np.testing.assert_allclose(rec["depth"], client.reconstruct(frames[-2:])["depth"], atol=1e-5)
    pred = grpc_client.predict(frames, horizon=1, steps=1, seed=1)
    assert pred.frames.shape == (1, H, W, 3) and pred.frames.dtype == np.uint8
    over_http = client.predict(frames, horizon=1, steps=1, seed=1)
    np.testing.assert_array_equal(pred.frames, over_http.frames)
    decoded = grpc_client.predict(frames, horizon=1, steps=1, seed=1, render="decoded")
    np.testing.assert_array_equal(
        decoded.frames, client.predict(frames, horizon=1, steps=1, seed=1, render="decoded").frames)


def test_a_drive_session_answers_the_stateless_plans(grpc_client, client, sequence):
    frames, ego = sequence["frames"], sequence["meta"]["ego"]
    with grpc_client.session(command="left") as s:
        for i, (f, e) in enumerate(zip(frames, ego)):
            pushed = s.push(f, ego=e, seed=3)
            stateless = client.plan(frames[: i + 1], ego=ego[: i + 1], command="left", seed=3)
            np.testing.assert_allclose(pushed, stateless, atol=1e-5)
    assert s.replays == 0


def test_errors_carry_the_grpc_code_and_the_http_status(grpc_client, sequence):
    with pytest.raises(UniDWMGrpcError) as e:
        grpc_client.plan(sequence["frames"], command="up")
    assert isinstance(e.value, UniDWMError)
    assert e.value.code.name == "INVALID_ARGUMENT" and e.value.status == 400
    assert "command" in e.value.message
