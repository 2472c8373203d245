"""gRPC client of `unidwm serve` (`unidwm.v1.WorldModel`): `pip install "unidwm-client[grpc]"`.

    from unidwm_client.grpc import GrpcClient
    with GrpcClient("127.0.0.1:8081") as c:
        poses = c.plan(frames, ego=(10, 0, 0, 0), command="left")
        with c.session(command="left") as s:       # one `Drive` stream
            for f in frames:
                poses = s.push(f)

The calls take and return what `Client`'s do. The messages are built at run time from the
descriptor of `proto/unidwm.proto` that ships with the package (`unidwm.desc`, checked against
the server's build by the server's tests), so no generated code pins a protobuf version.
"""

from __future__ import annotations

import json
import queue
from importlib import resources
from types import SimpleNamespace
from typing import Any, Dict, Iterator, List, Optional

import grpc
import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from ._frames import Frame, decode_png, encode_frames
from .client import (Prediction, Trajectory, UniDWMError, _ClosedOnExit, _Sent, _Window,
                     ego_json)

SERVICE = "/unidwm.v1.WorldModel/"

# gRPC status codes as the HTTP statuses the server answers for the same errors.
_HTTP_STATUS = {
    grpc.StatusCode.INVALID_ARGUMENT: 400,
    grpc.StatusCode.FAILED_PRECONDITION: 422,
    grpc.StatusCode.UNAUTHENTICATED: 401,
    grpc.StatusCode.PERMISSION_DENIED: 403,
    grpc.StatusCode.NOT_FOUND: 404,
    grpc.StatusCode.RESOURCE_EXHAUSTED: 429,
    grpc.StatusCode.UNAVAILABLE: 503,
    grpc.StatusCode.DEADLINE_EXCEEDED: 504,
}


class UniDWMGrpcError(UniDWMError):
    """An error answer over gRPC: `code` is the gRPC status code, `status` the HTTP status the
    server gives the same error over HTTP (500 for the others)."""

    def __init__(self, error: grpc.RpcError):
        code = error.code()
        request_id = dict(error.trailing_metadata() or ()).get("x-request-id")
        super().__init__(_HTTP_STATUS.get(code, 500), error.details() or code.name,
                         request_id=request_id)
        self.code = code


def _messages() -> SimpleNamespace:
    data = resources.files("unidwm_client").joinpath("unidwm.desc").read_bytes()
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(data).file:
        pool.Add(f)
    names = ["EgoStatus", "FrameInput", "PlanRequest", "PlanResponse", "ReconstructRequest",
             "ReconstructResponse", "PredictRequest", "PredictResponse", "DriveRequest",
             "DriveResponse"]
    return SimpleNamespace(**{
        n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"unidwm.v1.{n}"))
        for n in names})


pb = _messages()


def _egos(ego: Any) -> List[Any]:
    """The ego statuses as messages, read as `Client` reads them (`ego_json`)."""
    text = ego_json(ego)
    if text is None:
        return []
    v = json.loads(text)
    return [pb.EgoStatus(**e) for e in (v if isinstance(v, list) else [v])]


def _input(frames: Any, ego: Any, command: Optional[str], seed: Optional[int]) -> Any:
    return pb.FrameInput(frames=encode_frames(frames), ego=_egos(ego), command=command or "",
                         seed=seed or 0)


def _trajectory(t: Any) -> Trajectory:
    return Trajectory([[p.x, p.y, p.heading] for p in t.poses], t.interval_s)


def _tensor(t: Any) -> np.ndarray:
    return np.frombuffer(t.data, dtype="<f4").reshape(list(t.shape)).copy()


def _poses(poses: Any) -> np.ndarray:
    return np.asarray([[p.x, p.y, p.heading] for p in poses], dtype=np.float32)


class GrpcClient(_ClosedOnExit):
    """A blocking gRPC client: `GrpcClient("127.0.0.1:8081", api_key=None, timeout=60.0)`."""

    def __init__(self, target: str = "127.0.0.1:8081", api_key: Optional[str] = None,
                 timeout: float = 60.0, max_message_mb: int = 64):
        limit = max_message_mb << 20
        self._channel = grpc.insecure_channel(target, options=[
            ("grpc.max_send_message_length", limit), ("grpc.max_receive_message_length", limit)])
        self._metadata = [("authorization", f"Bearer {api_key}")] if api_key else []
        self._timeout = timeout

    def _unary(self, method: str, request: Any, answer: Any) -> Any:
        call = self._channel.unary_unary(SERVICE + method,
                                         request_serializer=lambda m: m.SerializeToString(),
                                         response_deserializer=answer.FromString)
        try:
            return call(request, timeout=self._timeout, metadata=self._metadata)
        except grpc.RpcError as e:
            raise UniDWMGrpcError(e) from None

    def plan(self, frames, ego=None, command=None, steps=None, seed=None) -> Trajectory:
        r = self._unary("Plan", pb.PlanRequest(input=_input(frames, ego, command, seed),
                                               steps=steps or 0), pb.PlanResponse)
        return _trajectory(r.trajectory)

    def reconstruct(self, frames, ego=None, command=None) -> Dict[str, np.ndarray]:
        """`depth (n, H, W)`, `points (n, H, W, 3)`, `depth_conf`, `points_conf`,
        `ego_poses (n, 3)`, as `Client.reconstruct`."""
        r = self._unary("Reconstruct",
                        pb.ReconstructRequest(input=_input(frames, ego, command, None)),
                        pb.ReconstructResponse)
        out = {k: np.stack([_tensor(getattr(f, k)) for f in r.frames])
               for k in ("depth", "points", "depth_conf", "points_conf")}
        out["ego_poses"] = _poses(r.ego_poses)
        return out

    def predict(self, frames, horizon=1, steps=None, seed=None, ego=None,
                command=None, render=None) -> Prediction:
        r = self._unary("Predict", pb.PredictRequest(input=_input(frames, ego, command, seed),
                                                     horizon=horizon, steps=steps or 0,
                                                     render=render or ""),
                        pb.PredictResponse)
        return Prediction(
            frames=np.stack([decode_png(f.png) for f in r.frames]),
            depth=np.stack([_tensor(f.geometry.depth) for f in r.frames]),
            trajectory=_trajectory(r.trajectory),
            ego_poses=_poses([f.ego_pose for f in r.frames]),
        )

    def session(self, command=None, replay: bool = True) -> "GrpcSession":
        """A `Drive` stream, as a context manager that closes it."""
        return GrpcSession(self, command, replay)

    def close(self) -> None:
        self._channel.close()


class _Stream:
    """One open `Drive` call: messages go in through a queue, answers come back in order."""

    def __init__(self, client: GrpcClient):
        self._outbox: "queue.Queue[Any]" = queue.Queue()
        drive = client._channel.stream_stream(SERVICE + "Drive",
                                              request_serializer=lambda m: m.SerializeToString(),
                                              response_deserializer=pb.DriveResponse.FromString)
        self._answers: Iterator[Any] = drive(iter(self._outbox.get, None),
                                             metadata=client._metadata)

    def send(self, sent: _Sent) -> "tuple[Trajectory, int]":
        m = pb.DriveRequest(frame=sent.frame, command=sent.command or "")
        if sent.ego is not None:
            m.ego.CopyFrom(pb.EgoStatus(**json.loads(sent.ego)))
        if sent.steps is not None:
            m.steps = sent.steps
        if sent.seed is not None:
            m.seed = sent.seed
        self._outbox.put(m)
        try:
            r = next(self._answers)
        except grpc.RpcError as e:
            raise UniDWMGrpcError(e) from None
        except StopIteration:
            raise UniDWMError(503, "the server ended the Drive stream") from None
        return _trajectory(r.trajectory), r.frames_in_window

    def close(self) -> None:
        self._outbox.put(None)
        self._answers.cancel()


class GrpcSession(_ClosedOnExit):
    """`Session` over `Drive` streams: the first push opens a stream (its command the
    session's), each push answers the plan of the window. When a stream breaks because the
    server went away or lost it (UNAVAILABLE, NOT_FOUND, or the stream ended), a new stream is
    opened and the window's frames are pushed again first, as `Session` does over HTTP
    (`replay=False` turns that off); `replays` counts them. After any other error the stream
    is gone too (the server ends a stream on a bad message) and the next push replays."""

    _LOST = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.NOT_FOUND)

    def __init__(self, client: GrpcClient, command=None, replay: bool = True):
        self._client, self._command, self._replay = client, command, replay
        self._window = _Window(command)
        self._stream: Optional[_Stream] = None
        self.replays = 0
        self.frames_in_window = 0

    def _send(self, sent: _Sent) -> "tuple[Trajectory, int]":
        if self._stream is None:
            self._stream = _Stream(self._client)
            earlier = self._window.replay() if self._replay else []
            if earlier:
                self.replays += 1
            for old in earlier:
                self._stream.send(old)
            if not earlier and sent.command is None:
                sent = _Sent(sent.frame, sent.ego, self._command, sent.steps, sent.seed)
        return self._stream.send(sent)

    def _drop_stream(self) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def push(self, frame: Frame, ego=None, command=None, steps=None, seed=None) -> Trajectory:
        sent = _Sent.of(frame, ego, command, steps, seed)
        try:
            plan, in_window = self._send(sent)
        except UniDWMError as e:
            self._drop_stream()
            lost = getattr(e, "code", None) in self._LOST or e.status == 503
            if not (self._replay and lost):
                raise
            plan, in_window = self._send(sent)
        self._window.keep(sent, in_window)
        self.frames_in_window = in_window
        return plan

    def close(self) -> None:
        self._drop_stream()
        self._window.clear()
