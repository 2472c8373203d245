"""Sessions that survive the server: SIGKILL in the middle of a 20-push session, a new server on
the same addresses, and every plan still the stateless plan of its window (the client replays
the window into a new session once, on the 404 / UNAVAILABLE that the new server answers)."""

import numpy as np
import pytest

from conftest import Server, free_port
from unidwm_client import Client
from unidwm_client.grpc import GrpcClient

PUSHES, KILL_AFTER, SEED = 20, 9, 11


def drive(sequence):
    """20 pushes: the sequence's 4 frames over and over, each with its own ego status."""
    frames, ego = sequence["frames"], sequence["meta"]["ego"]

    def status(i):
        e = ego[i % len(ego)]
        return {"velocity": [e["velocity"][0] + 0.1 * i, e["velocity"][1]],
                "acceleration": list(e.get("acceleration", [0.0, 0.0]))}

    return [(frames[i % len(frames)], status(i)) for i in range(PUSHES)]


def stateless(http: Client, pushes, i: int, window: int):
    """The plan of push `i`'s window (its last `window` pushes), asked without a session."""
    seen = pushes[i + 1 - window: i + 1]
    return http.plan([f for f, _ in seen], ego=[e for _, e in seen], command="left", seed=SEED)


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_a_session_survives_sigkill_and_restart(sequence, transport):
    pushes = drive(sequence)
    addr, grpc_addr = f"127.0.0.1:{free_port()}", f"127.0.0.1:{free_port()}"
    server = Server(addr=addr, grpc_addr=grpc_addr)
    plans, windows = [], []
    try:
        http = Client(server.http)
        client = http if transport == "http" else GrpcClient(grpc_addr)
        with client.session(command="left") as s:
            for i, (frame, ego) in enumerate(pushes):
                plans.append(s.push(frame, ego=ego, seed=SEED))
                windows.append(s.frames_in_window)
                if i == KILL_AFTER:
                    server.kill()
                    server = Server(addr=addr, grpc_addr=grpc_addr)
            assert s.replays == 1, "one replay, after the restart"
        history = max(windows)
        assert history > 1 and windows == [min(i + 1, history) for i in range(PUSHES)], windows
        for i, plan in enumerate(plans):
            np.testing.assert_allclose(plan, stateless(http, pushes, i, windows[i]), atol=1e-5,
                                       err_msg=f"push {i}")
    finally:
        server.stop()
