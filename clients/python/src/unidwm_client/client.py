"""HTTP clients of `unidwm serve`: `Client` (blocking) and `AsyncClient` (asyncio).

Both build each call from the same request description and parse the answer with the same
functions; only the transport differs.
"""

from __future__ import annotations

import base64
import io
import json
import uuid
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Union

import httpx
import numpy as np

from ._frames import Frame, decode_png, encode_frame, encode_frames

MODEL = "unidwm"
COMMANDS = ("left", "straight", "right", "unknown")

Ego = Union[Mapping[str, Sequence[float]], Sequence[float], np.ndarray]


class UniDWMError(Exception):
    """An error answer of the server: its HTTP `status`, the request `field` it names (or
    None) and its one-line `message`."""

    def __init__(self, status: int, message: str, field: Optional[str] = None,
                 request_id: Optional[str] = None):
        super().__init__(f"{status}: {message}" + (f" (field {field})" if field else ""))
        self.status = status
        self.message = message
        self.field = field
        self.request_id = request_id


class Trajectory(np.ndarray):
    """The planned ego poses, `(8, 3)` float32 (x forward, y left, heading in rad, in the current
    ego frame), one every `interval_s` seconds. `guard`, over HTTP from a model with a plan
    guard (the shipped default): `{"obstacle_m": metres from the ego's front to the first
    obstacle on the path, or None, "braked": whether the plan was slowed for it}`; else None."""

    interval_s: float
    guard: Optional[Mapping[str, Any]]

    def __new__(cls, poses: Any, interval_s: float, guard: Optional[Mapping[str, Any]] = None):
        obj = np.asarray(poses, dtype=np.float32).view(cls)
        obj.interval_s = float(interval_s)
        obj.guard = guard
        return obj

    def __array_finalize__(self, obj: Any) -> None:
        self.interval_s = getattr(obj, "interval_s", 0.5)
        self.guard = getattr(obj, "guard", None)


@dataclass
class Prediction:
    """The predicted next frames: `frames` `(K, H, W, 3)` uint8, `depth` `(K, H, W)` float32 and
    the plan."""

    frames: np.ndarray
    depth: np.ndarray
    trajectory: Trajectory
    ego_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))


def ego_json(ego: Optional[Union[Ego, Sequence[Ego]]]) -> Optional[str]:
    """The ego status as the server's JSON: one `{"velocity", "acceleration"}` object, or a list
    of them (one per frame). Accepts those dicts or `(vx, vy, ax, ay)` sequences."""
    if ego is None:
        return None

    def one(e: Any) -> Dict[str, List[float]]:
        if isinstance(e, Mapping):
            return {"velocity": [float(v) for v in e["velocity"]],
                    "acceleration": [float(v) for v in e.get("acceleration", (0.0, 0.0))]}
        v = [float(x) for x in np.asarray(e, dtype=np.float64).reshape(-1)]
        if len(v) != 4:
            raise ValueError(f"an ego status is (vx, vy, ax, ay), not {len(v)} numbers")
        return {"velocity": v[:2], "acceleration": v[2:]}

    if isinstance(ego, Mapping):
        return json.dumps(one(ego))
    if isinstance(ego, (list, tuple)) and ego and isinstance(ego[0], Mapping):
        return json.dumps([one(e) for e in ego])
    arr = np.asarray(ego, dtype=np.float64)
    return json.dumps(one(arr) if arr.ndim == 1 else [one(e) for e in arr])


def tensor(v: Mapping[str, Any]) -> np.ndarray:
    """A `{"shape", "dtype": "float32", "data_b64"}` tensor of the server's JSON."""
    data = np.frombuffer(base64.b64decode(v["data_b64"]), dtype="<f4")
    return data.reshape(v["shape"]).astype(np.float32)


def trajectory(v: Mapping[str, Any]) -> Trajectory:
    return Trajectory(v["poses"], v["interval_s"], v.get("guard"))


@dataclass
class Call:
    """One HTTP request and how to read its answer."""

    method: str
    path: str
    parse: Callable[[httpx.Response], Any]
    params: Dict[str, Any] = field(default_factory=dict)
    files: Optional[List[Any]] = None
    data: Optional[Dict[str, str]] = None
    json: Any = None
    ok: Sequence[int] = (200,)
    headers: Dict[str, str] = field(default_factory=dict)


def _options(**values: Any) -> Dict[str, Any]:
    return {k: v for k, v in values.items() if v is not None}


def _form(frames: List[bytes], ego: Optional[str], command: Optional[str]):
    files = [("frame", (f"frame{i}", f, "application/octet-stream")) for i, f in enumerate(frames)]
    data = _options(ego=ego, command=command)
    return files, data


def _json(r: httpx.Response) -> Any:
    return r.json()


def _plan(r: httpx.Response) -> Trajectory:
    return trajectory(r.json()["trajectory"])


def _pushed(r: httpx.Response) -> "tuple[Trajectory, int]":
    v = r.json()
    return trajectory(v["trajectory"]), int(v["frames_in_window"])


@dataclass(frozen=True)
class _Sent:
    """One push as it went over the wire (the frame encoded, the ego as JSON)."""

    frame: bytes
    ego: Optional[str]
    command: Optional[str]
    steps: Optional[int]
    seed: Optional[int]

    @staticmethod
    def of(frame, ego=None, command=None, steps=None, seed=None) -> "_Sent":
        if ego is not None and not isinstance(ego, Mapping) and np.asarray(ego).ndim != 1:
            raise ValueError("a push carries one ego status")
        return _Sent(encode_frame(frame), ego_json(ego), command, steps, seed)


class _Window:
    """The pushes in the server's window of a session, oldest first, to replay into a new
    session when the server no longer knows the old one (it restarted, or the push reached
    another replica). The server keeps the last frames (`frames_in_window` of them, each with
    its ego status) and the last command named; a plan depends on nothing else, so replaying
    them, each with the command in force when it was pushed, gives the new session the old
    one's state. Replayed pushes ask for one trajectory step: their plans are thrown away."""

    def __init__(self, command: Optional[str]) -> None:
        self._command = command
        self._sent: "deque[_Sent]" = deque()

    def keep(self, sent: _Sent, frames_in_window: int) -> None:
        self._command = sent.command or self._command
        self._sent.append(_Sent(sent.frame, sent.ego, self._command, sent.steps, sent.seed))
        while len(self._sent) > frames_in_window:
            self._sent.popleft()

    def replay(self) -> List[_Sent]:
        return [_Sent(s.frame, s.ego, s.command, 1, s.seed) for s in self._sent]

    def clear(self) -> None:
        self._sent.clear()


# Sent with every request of one session, for ingresses that route on a header (docs/deploy.md).
SESSION_KEY_HEADER = "x-unidwm-session-key"


def _keyed(call: Call, key: str) -> Call:
    call.headers[SESSION_KEY_HEADER] = key
    return call


def _lost(e: UniDWMError) -> bool:
    """The server answered that it does not know the session."""
    return e.status == 404 and e.field == "session"


def _npz(r: httpx.Response) -> Dict[str, np.ndarray]:
    with np.load(io.BytesIO(r.content)) as z:
        return {k: z[k] for k in z.files}


def _prediction(r: httpx.Response) -> Prediction:
    v = r.json()
    frames = v["frames"]
    return Prediction(
        frames=np.stack([decode_png(base64.b64decode(f["png_b64"])) for f in frames]),
        depth=np.stack([tensor(f["depth"]) for f in frames]),
        trajectory=trajectory(v["trajectory"]),
        ego_poses=np.asarray([f["ego_pose"] for f in frames], dtype=np.float32),
    )


def _error(r: httpx.Response) -> UniDWMError:
    try:
        v = r.json()
        return UniDWMError(r.status_code, v.get("error", r.text), v.get("field"),
                           v.get("request_id"))
    except ValueError:
        return UniDWMError(r.status_code, r.text.strip() or r.reason_phrase)


class _Calls:
    """Every call of the API, as request descriptions."""

    @staticmethod
    def plan(frames, ego=None, command=None, steps=None, seed=None) -> Call:
        files, data = _form(encode_frames(frames), ego_json(ego), command)
        return Call("POST", "/v1/plan", _plan, _options(steps=steps, seed=seed), files, data)

    @staticmethod
    def reconstruct(frames, ego=None, command=None) -> Call:
        files, data = _form(encode_frames(frames), ego_json(ego), command)
        return Call("POST", "/v1/reconstruct", _npz, {"format": "npz"}, files, data)

    @staticmethod
    def predict(frames, horizon=1, steps=None, seed=None, ego=None, command=None,
                render=None) -> Call:
        files, data = _form(encode_frames(frames), ego_json(ego), command)
        params = _options(horizon=horizon, steps=steps, seed=seed, render=render)
        return Call("POST", "/v1/predict", _prediction, params, files, data)

    @staticmethod
    def metadata() -> Call:
        return Call("GET", f"/v2/models/{MODEL}", _json)

    @staticmethod
    def open_session(command=None, ttl_s=None) -> Call:
        body = _options(command=command, ttl_s=ttl_s)
        return Call("POST", "/v1/sessions", _json, json=body, ok=(201,))

    @staticmethod
    def push(session_id, frame, ego=None, command=None, steps=None, seed=None) -> Call:
        return _Calls.push_sent(session_id, _Sent.of(frame, ego, command, steps, seed))

    @staticmethod
    def push_sent(session_id, sent: "_Sent") -> Call:
        files, data = _form([sent.frame], sent.ego, sent.command)
        return Call("POST", f"/v1/sessions/{session_id}/frames", _pushed,
                    _options(steps=sent.steps, seed=sent.seed), files, data)

    @staticmethod
    def close_session(session_id) -> Call:
        return Call("DELETE", f"/v1/sessions/{session_id}", lambda r: None, ok=(204, 404))


def _headers(api_key: Optional[str]) -> Dict[str, str]:
    return {"authorization": f"Bearer {api_key}"} if api_key else {}


def _answer(call: Call, r: httpx.Response) -> Any:
    if r.status_code not in call.ok:
        raise _error(r)
    return call.parse(r)


def _health(live: httpx.Response, ready: httpx.Response) -> Dict[str, bool]:
    return {"live": live.status_code == 200, "ready": ready.status_code == 200}


class _ClosedOnExit:
    """A context manager whose exit calls `close()`."""

    def __enter__(self):
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class Client(_ClosedOnExit):
    """A blocking client: `Client("http://127.0.0.1:8080", api_key=None, timeout=60.0)`.

    `frames` arguments take file paths, PNG/JPEG bytes, PIL images or HxWx3 uint8 arrays (one,
    or a sequence oldest first); `ego` a `{"velocity": [vx, vy], "acceleration": [ax, ay]}`
    dict or `(vx, vy, ax, ay)`, for every frame or one per frame; `command` one of
    `left | straight | right | unknown`. Error answers raise `UniDWMError`.
    """

    def __init__(self, url: str = "http://127.0.0.1:8080", api_key: Optional[str] = None,
                 timeout: float = 60.0):
        self._http = httpx.Client(base_url=url.rstrip("/"), headers=_headers(api_key),
                                  timeout=timeout)

    def _run(self, call: Call) -> Any:
        r = self._http.request(call.method, call.path, params=call.params, files=call.files,
                               data=call.data, json=call.json, headers=call.headers)
        return _answer(call, r)

    def plan(self, frames, ego=None, command=None, steps=None, seed=None) -> Trajectory:
        return self._run(_Calls.plan(frames, ego, command, steps, seed))

    def reconstruct(self, frames, ego=None, command=None) -> Dict[str, np.ndarray]:
        """`depth (n, H, W)`, `points (n, H, W, 3)`, `depth_conf`, `points_conf`,
        `ego_poses (n, 3)`."""
        return self._run(_Calls.reconstruct(frames, ego, command))

    def predict(self, frames, horizon=1, steps=None, seed=None, ego=None,
                command=None, render=None) -> Prediction:
        """The next `horizon` frames and the plan. `render="decoded"` asks for the RGB
        decoder's frames instead of the newest frame drawn at each predicted pose."""
        return self._run(_Calls.predict(frames, horizon, steps, seed, ego, command, render))

    def health(self) -> Dict[str, bool]:
        return _health(self._http.get("/health/live"), self._http.get("/health/ready"))

    def metadata(self) -> Dict[str, Any]:
        return self._run(_Calls.metadata())

    def session(self, command=None, ttl_s=None, replay: bool = True) -> "Session":
        """A streaming session (`/v1/sessions`), as a context manager that closes it."""
        return Session(self, command, ttl_s, replay)

    def close(self) -> None:
        self._http.close()


class _SessionCalls:
    """What `Session` and `AsyncSession` share: the session's id, its routing key, the window
    to replay, and the calls they send (each carrying the key)."""

    def __init__(self, command=None, ttl_s=None, replay: bool = True):
        self._command, self._ttl, self._replay = command, ttl_s, replay
        self._window = _Window(command)
        self.id: Optional[str] = None
        self.key = uuid.uuid4().hex
        self.replays = 0
        self.frames_in_window = 0

    def _open_call(self) -> Call:
        return _keyed(_Calls.open_session(self._command, self._ttl), self.key)

    def _push_call(self, sent: _Sent) -> Call:
        return _keyed(_Calls.push_sent(self.id, sent), self.key)

    def _close_call(self) -> Call:
        return _keyed(_Calls.close_session(self.id), self.key)

    def _lost(self, e: UniDWMError) -> bool:
        """Whether to replay: the server does not know the session, and replay is on. The
        session then has no id until it is opened again."""
        if not (self._replay and _lost(e)):
            return False
        self.id, self.replays = None, self.replays + 1
        return True

    def _answered(self, sent: _Sent, answer: "tuple[Trajectory, int]") -> Trajectory:
        plan, in_window = answer
        self._window.keep(sent, in_window)
        self.frames_in_window = in_window
        return plan

    def _closed(self) -> None:
        self.id = None
        self._window.clear()


class Session(_SessionCalls):
    """One car's stream: each `push` sends one frame (and its ego status) and returns the plan
    of the last frames in the window (`frames_in_window` of them, up to the model's history).
    Opened on entering the `with` block (or at the first push), closed on leaving it.

    When the server answers that it does not know the session (it restarted, or the push
    reached another replica), the session is opened anew and the frames of its window are
    pushed again before this one (`replay=False` turns that off): that push is slower, and its
    plan is the one the old session would have given. `replays` counts them."""

    def __init__(self, client: Client, command=None, ttl_s=None, replay: bool = True):
        super().__init__(command, ttl_s, replay)
        self._client = client

    def open(self) -> "Session":
        if self.id is None:
            self.id = self._client._run(self._open_call())["session_id"]
        return self

    def push(self, frame: Frame, ego=None, command=None, steps=None, seed=None) -> Trajectory:
        sent = _Sent.of(frame, ego, command, steps, seed)
        self.open()
        try:
            answer = self._client._run(self._push_call(sent))
        except UniDWMError as e:
            if not self._lost(e):
                raise
            self.open()
            for old in self._window.replay():
                self._client._run(self._push_call(old))
            answer = self._client._run(self._push_call(sent))
        return self._answered(sent, answer)

    def close(self) -> None:
        if self.id is not None:
            self._client._run(self._close_call())
            self._closed()

    def __enter__(self) -> "Session":
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()


class AsyncClient:
    """The asyncio twin of `Client`, with the same calls as coroutines."""

    def __init__(self, url: str = "http://127.0.0.1:8080", api_key: Optional[str] = None,
                 timeout: float = 60.0):
        self._http = httpx.AsyncClient(base_url=url.rstrip("/"), headers=_headers(api_key),
                                       timeout=timeout)

    async def _run(self, call: Call) -> Any:
        r = await self._http.request(call.method, call.path, params=call.params,
                                     files=call.files, data=call.data, json=call.json,
                                     headers=call.headers)
        return _answer(call, r)

    async def plan(self, frames, ego=None, command=None, steps=None, seed=None) -> Trajectory:
        return await self._run(_Calls.plan(frames, ego, command, steps, seed))

    async def reconstruct(self, frames, ego=None, command=None) -> Dict[str, np.ndarray]:
        return await self._run(_Calls.reconstruct(frames, ego, command))

    async def predict(self, frames, horizon=1, steps=None, seed=None, ego=None,
                      command=None, render=None) -> Prediction:
        return await self._run(_Calls.predict(frames, horizon, steps, seed, ego, command,
                                              render))

    async def health(self) -> Dict[str, bool]:
        return _health(await self._http.get("/health/live"),
                       await self._http.get("/health/ready"))

    async def metadata(self) -> Dict[str, Any]:
        return await self._run(_Calls.metadata())

    def session(self, command=None, ttl_s=None, replay: bool = True) -> "AsyncSession":
        return AsyncSession(self, command, ttl_s, replay)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.aclose()


class AsyncSession(_SessionCalls):
    """`Session` for `AsyncClient`: `async with client.session() as s: await s.push(...)`,
    with the same replay when the server has lost the session."""

    def __init__(self, client: AsyncClient, command=None, ttl_s=None, replay: bool = True):
        super().__init__(command, ttl_s, replay)
        self._client = client

    async def open(self) -> "AsyncSession":
        if self.id is None:
            self.id = (await self._client._run(self._open_call()))["session_id"]
        return self

    async def push(self, frame: Frame, ego=None, command=None, steps=None,
                   seed=None) -> Trajectory:
        sent = _Sent.of(frame, ego, command, steps, seed)
        await self.open()
        try:
            answer = await self._client._run(self._push_call(sent))
        except UniDWMError as e:
            if not self._lost(e):
                raise
            await self.open()
            for old in self._window.replay():
                await self._client._run(self._push_call(old))
            answer = await self._client._run(self._push_call(sent))
        return self._answered(sent, answer)

    async def close(self) -> None:
        if self.id is not None:
            await self._client._run(self._close_call())
            self._closed()

    async def __aenter__(self) -> "AsyncSession":
        return await self.open()

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()
