"""A :class:`~corevla.policy.protocol.Policy` that queries a policy server.

Speaks the protocol of :mod:`corevla.policy.serve` (openpi's websocket + msgpack-numpy
frames with CoRe's extension keys, docs/serving.md). For the same observation, prompt, K
and noise it returns bit-identical actions and latents to the served policy run in
process: an integer ``noise`` travels as ``noise_seed``; a ``torch.Generator`` travels as
its state (``noise_state``) and is advanced to the state the server returns, exactly as
in-process sampling would have advanced it.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from corevla.policy import msgpack_numpy
from corevla.policy.protocol import PolicyMetadata, check_output
from corevla.policy.serve import CONTROL_KEY, PROTOCOL, observation_to_request, parse_error_frame
from corevla.types import Observation, PolicyOutput


def connect_sync(uri: str, **kw):
    """``websockets.sync.client.connect`` returning a connection, across websockets versions."""
    import inspect

    import websockets.sync.client as wsc

    if "legacy" in inspect.signature(wsc.connect).parameters:
        kw["legacy"] = True  # websockets >= 17: a plain connection, no context-manager warning
    return wsc.connect(uri, **kw)


class RemotePolicyError(RuntimeError):
    """The server answered with an error frame; ``code`` is its rule name."""

    def __init__(self, code: str, message: str):
        super().__init__(f"policy server refused the request [{code}]: {message}")
        self.code = code
        self.server_message = message


class RemotePolicy:
    """Client side of ``corevla serve``; usable wherever a Policy is expected.

    ``RemotePolicy("127.0.0.1", 8000, api_key=None)`` or ``RemotePolicy("ws://host:port")``.
    Waits up to ``connect_timeout_s`` for the server to come up. Not thread-safe across
    concurrent calls (a lock serializes them). If the server goes away during a request,
    that request raises ``ConnectionError`` and the next one connects again (waiting up to
    ``connect_timeout_s``), provided the server comes back with the same policy metadata:
    requests that carry their noise (CoRe's always do) answer as before; the server's own
    sampling stream (``noise=None``) restarts with the server.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = None,
        api_key: str | None = None,
        connect_timeout_s: float = 30.0,
        max_frame_bytes: int | None = 256 * 1024 * 1024,
    ):
        uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
        if port is not None:
            uri += f":{port}"
        self.uri = uri
        self._api_key = api_key
        self._max_frame_bytes = max_frame_bytes
        self._lock = threading.Lock()
        self._connect_timeout_s = connect_timeout_s
        self._ws, self._closed = None, False
        frame = self._open()
        self.server_info = frame
        self.metadata = PolicyMetadata.from_dict(frame["policy"])

    def _open(self) -> dict:
        """Connect and read the server's metadata frame."""
        self._ws = self._connect(self._connect_timeout_s)
        frame = self._recv()
        if not isinstance(frame, dict) or frame.get("protocol") != PROTOCOL:
            self.close()
            raise RuntimeError(
                f"server at {self.uri} does not speak {PROTOCOL} (metadata frame: {str(frame)[:200]}); "
                "a plain openpi server cannot return K samples or latents"
            )
        return frame

    def _connect(self, timeout_s: float):
        from websockets.exceptions import InvalidStatus

        headers = {"Authorization": f"Api-Key {self._api_key}"} if self._api_key else None
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return connect_sync(
                    self.uri, compression=None, max_size=self._max_frame_bytes,
                    additional_headers=headers, open_timeout=max(1.0, timeout_s),
                )
            except InvalidStatus as e:
                body = (e.response.body or b"").decode(errors="replace").strip()
                raise RemotePolicyError("handshake", f"HTTP {e.response.status_code}: {body}") from None
            except (ConnectionRefusedError, OSError):
                if time.monotonic() > deadline:
                    raise ConnectionError(f"no policy server at {self.uri} after {timeout_s:g} s: start one with "
                                          "`corevla serve --policy NAME_OR_PATH --port PORT`") from None
                time.sleep(0.1)

    def _recv(self):
        msg = self._ws.recv()
        if isinstance(msg, str):
            raise RemotePolicyError(*parse_error_frame(msg))
        return msgpack_numpy.unpackb(msg, max_array_bytes=self._max_frame_bytes or 2**62)

    def _call(self, req: dict) -> dict:
        from websockets.exceptions import ConnectionClosed

        with self._lock:
            if self._closed:
                raise RuntimeError(f"this RemotePolicy ({self.uri}) is closed")
            if self._ws is None:  # the server went away during an earlier request
                frame = self._open()
                if frame.get("policy") != self.server_info["policy"]:
                    self.close()
                    raise RuntimeError(
                        f"the server at {self.uri} came back with another policy "
                        f"({frame.get('policy', {}).get('name')!r}, was {self.metadata.name!r})"
                    )
            try:
                self._ws.send(msgpack_numpy.packb(req))
                return self._recv()
            except ConnectionClosed as e:
                self._ws = None
                raise ConnectionError(
                    f"the policy server at {self.uri} closed the connection during a request ({e}); restart it "
                    f"(`corevla serve ...`): the next request connects again, waiting up to "
                    f"{self._connect_timeout_s:g} s"
                ) from None

    # -- Policy protocol
    def infer(self, obs: Observation, prompt: str, samples: int = 1, noise=None) -> PolicyOutput:
        """K samples of one query; ``noise`` is None, an int seed or a CPU torch.Generator."""
        seed = state = gen = None
        if noise is None:
            pass
        elif isinstance(noise, (int, np.integer)) and not isinstance(noise, bool):
            seed = int(noise)
        else:
            import torch

            if not isinstance(noise, torch.Generator) or noise.device.type != "cpu":
                raise TypeError(f"noise must be None, an int seed or a CPU torch.Generator, got {noise!r}")
            gen = noise
            state = gen.get_state().numpy().tobytes()
        want_latent = self.metadata.latent_dim > 0
        req = observation_to_request(
            obs, prompt, samples, noise_seed=seed, noise_state=state, want_latent=want_latent
        )
        resp = self._call(req)
        actions = np.array(resp["actions_samples"])  # copy: writable, detached from the frame
        latent = np.array(resp["latent"]) if want_latent else None
        if gen is not None:
            import torch

            gen.set_state(torch.frombuffer(bytearray(resp["noise_state"]), dtype=torch.uint8))
        return check_output(PolicyOutput(actions=actions, latent=latent), self.metadata, samples)

    def reset(self, seed: int | None = None) -> None:
        self._call({CONTROL_KEY: "reset", "seed": seed})

    def get_rng_state(self) -> bytes:
        return bytes(self._call({CONTROL_KEY: "get_rng_state"})["rng_state"])

    def set_rng_state(self, state: bytes) -> None:
        self._call({CONTROL_KEY: "set_rng_state", "rng_state": bytes(state)})

    def close(self) -> None:
        self._closed = True
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
