"""Every call of the client against a real server, on a `unidwm sim` sequence."""

import asyncio

import numpy as np
import pytest
from PIL import Image

from unidwm_client import AsyncClient, Client, Trajectory, UniDWMError

H, W = 128, 224  # the sim sequence's frames: maps and predicted frames come at their size


def test_health_and_metadata(client):
    assert client.health() == {"live": True, "ready": True}
    meta = client.metadata()
    assert meta["name"] == "unidwm"
    assert [t["name"] for t in meta["inputs"]] == ["FRAMES", "EGO", "COMMAND"]


def test_plan_takes_paths_bytes_pil_and_arrays_alike(client, sequence):
    paths = sequence["frames"]
    ego, command = sequence["meta"]["ego"], sequence["meta"]["command"]
    poses = client.plan(paths, ego=ego, command=command, seed=7)
    assert isinstance(poses, Trajectory)
    assert poses.shape == (8, 3) and poses.dtype == np.float32
    assert poses.interval_s == 0.5
    assert np.all(np.isfinite(poses))
    # The shipped default checks its plans against its own depth, and says what it found.
    assert set(poses.guard) == {"obstacle_m", "braked"}
    assert isinstance(poses.guard["braked"], bool)
    images = [Image.open(p) for p in paths]
    others = [
        [p.read_bytes() for p in paths],
        images,
        [np.asarray(i.convert("RGB")) for i in images],
        np.stack([np.asarray(i.convert("RGB")) for i in images]),
        [str(p) for p in paths],
    ]
    for frames in others:
        np.testing.assert_allclose(
            client.plan(frames, ego=ego, command=command, seed=7), poses, atol=1e-5)
    # Ego as (vx, vy, ax, ay) rows is the same ego.
    rows = [e["velocity"] + e["acceleration"] for e in ego]
    np.testing.assert_allclose(client.plan(paths, ego=rows, command=command, seed=7), poses,
                               atol=1e-5)
    # The plan follows the sequence's left turn forward, within a few metres of its future.
    future = np.asarray(sequence["meta"]["future_poses"], np.float32)
    assert poses[-1, 0] > 10
    assert np.mean(np.linalg.norm(poses[:, :2] - future[:, :2], axis=1)) < 3.0


def test_reconstruct_returns_the_npz_arrays(client, sequence):
    r = client.reconstruct(sequence["frames"][-2:])
    assert r["depth"].shape == (2, H, W)
    assert r["points"].shape == (2, H, W, 3)
    assert r["depth_conf"].shape == (2, H, W) and r["points_conf"].shape == (2, H, W)
    assert r["ego_poses"].shape == (2, 3)
    assert r["depth"].dtype == np.float32 and np.all(r["depth"] > 0)


def test_predict_returns_frames_depth_and_the_plan(client, sequence):
    p = client.predict(sequence["frames"], horizon=2, steps=2, seed=1,
                       ego=sequence["meta"]["ego"], command="left")
    assert p.frames.shape == (2, H, W, 3) and p.frames.dtype == np.uint8
    assert p.depth.shape == (2, H, W) and p.depth.dtype == np.float32
    assert p.trajectory.shape == (8, 3)
    assert p.ego_poses.shape == (2, 3)
    again = client.predict(sequence["frames"], horizon=2, steps=2, seed=1,
                           ego=sequence["meta"]["ego"], command="left")
    np.testing.assert_array_equal(again.frames, p.frames)
    # The decoder's own frames: the same size and plan, other pixels.
    decoded = client.predict(sequence["frames"], horizon=2, steps=2, seed=1,
                             ego=sequence["meta"]["ego"], command="left", render="decoded")
    assert decoded.frames.shape == p.frames.shape
    np.testing.assert_array_equal(decoded.trajectory, p.trajectory)
    assert not np.array_equal(decoded.frames, p.frames)


@pytest.mark.parametrize(
    "call, status, field",
    [
        (lambda c, f: c.plan(f + f[:1]), 422, "frames"),
        (lambda c, f: c.plan(f, command="backwards"), 400, "command"),
        (lambda c, f: c.plan(f, ego=[{"velocity": [1, 0]}] * 2), 422, "ego"),
        (lambda c, f: c.predict(f, horizon=99), 422, "horizon"),
        (lambda c, f: c.predict(f, render="sharp"), 400, "render"),
        (lambda c, f: c.plan([b"not an image"]), 400, "frame"),
    ],
)
def test_server_errors_carry_status_field_and_message(client, sequence, call, status, field):
    with pytest.raises(UniDWMError) as e:
        call(client, sequence["frames"])
    assert (e.value.status, e.value.field) == (status, field), e.value
    assert e.value.message and e.value.request_id


def test_client_side_refusals():
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        Client("http://127.0.0.1:9").plan(np.zeros((4, 4), np.uint8))
    with pytest.raises(TypeError):
        Client("http://127.0.0.1:9").plan([object()])


def test_api_key_is_sent_and_a_missing_one_refused(sequence):
    from conftest import Server

    keyed = Server("--api-key", "s3cret")
    try:
        with Client(keyed.http, api_key="s3cret") as c:
            assert c.plan(sequence["frames"][-1]).shape == (8, 3)
            assert c.health()["ready"]
        with Client(keyed.http) as c:
            assert c.health()["ready"]  # probes stay open
            with pytest.raises(UniDWMError) as e:
                c.plan(sequence["frames"][-1])
            assert e.value.status == 401
        with Client(keyed.http, api_key="wrong") as c:
            with pytest.raises(UniDWMError) as e:
                c.metadata()
            assert e.value.status == 401
    finally:
        keyed.stop()


def test_session_pushes_answer_the_stateless_plan_of_the_window(client, sequence):
    frames, ego = sequence["frames"], sequence["meta"]["ego"]
    with client.session(command="left") as s:
        assert s.id
        for i, (frame, e) in enumerate(zip(frames, ego)):
            pushed = s.push(frame, ego=e, seed=3)
            assert pushed.shape == (8, 3)
            stateless = client.plan(frames[: i + 1], ego=ego[: i + 1], command="left", seed=3)
            np.testing.assert_allclose(pushed, stateless, atol=1e-5)
        closed = s.id
    assert s.id is None
    # A closed session's id answers 404 `session`.
    from unidwm_client.client import _Calls
    with pytest.raises(UniDWMError) as e:
        client._run(_Calls.push(closed, frames[0]))
    assert (e.value.status, e.value.field) == (404, "session")


def test_async_client_matches_the_blocking_one(client, server, sequence):
    frames, ego = sequence["frames"], sequence["meta"]["ego"]
    expected = client.plan(frames, ego=ego, command="left", seed=5)

    async def run():
        async with AsyncClient(server.http) as a:
            assert (await a.health())["ready"]
            assert (await a.metadata())["name"] == "unidwm"
            plans = await asyncio.gather(
                *[a.plan(frames, ego=ego, command="left", seed=5) for _ in range(3)])
            rec = await a.reconstruct(frames[-1])
            pred = await a.predict(frames, horizon=1, steps=1, seed=1)
            async with a.session(command="left") as s:
                for f, e in zip(frames, ego):
                    pushed = await s.push(f, ego=e, seed=5)
            with pytest.raises(UniDWMError) as err:
                await a.plan(frames, command="up")
            return plans, rec, pred, pushed, err.value

    plans, rec, pred, pushed, err = asyncio.run(run())
    for p in plans:
        np.testing.assert_allclose(p, expected, atol=1e-5)
    np.testing.assert_allclose(pushed, expected, atol=1e-5)
    assert rec["depth"].shape == (1, H, W)
    assert pred.frames.shape == (1, H, W, 3)
    assert (err.status, err.field) == (400, "command")
