"""Serve any :class:`~corevla.policy.protocol.Policy` over openpi's websocket protocol.

The wire protocol is openpi's (docs/serving.md): msgpack frames with openpi's numpy
extension; on connect the server sends one metadata frame; then each binary request frame
gets exactly one response frame. A request is an observation dict,

    {"images": {camera: uint8 [h, w, 3]}, "state": [S] numbers, "prompt": str}

answered with ``{"actions": [H, A]}`` (sample 0), so an unmodified openpi
``WebsocketClientPolicy`` works. CoRe's extension keys, all optional, ask for what plain
serving does not return (paper, Sec. "Online Suffix OOD Detection": K samples and the
action-expert suffix latent; the handoff's restored sampling RNG):

    samples: K           -> response "actions_samples" [K, H, A]
    noise_seed: int      -> the K noise draws come from torch.Generator().manual_seed(seed)
    noise_state: bytes   -> ... from a torch CPU generator with this state; the response
                            carries "noise_state" after sampling, so a client generator
                            advances exactly as in process
    want_latent: bool    -> response "latent" [K, D]

A request ``{"corevla_control": op, ...}`` with op in reset / get_rng_state /
set_rng_state / metadata drives the rest of the Policy protocol.

Errors are a text frame ``corevla-serve error [code]: message`` (openpi's client raises it
as RuntimeError); the connection and the server stay up. The server binds to 127.0.0.1
unless told otherwise, checks ``Authorization: Api-Key <key>`` when a key is set (a wrong
key is refused at the handshake with HTTP 401), never unpickles, and runs inference in a
worker thread so its event loop keeps answering (pings, health checks, bad requests).
"""

from __future__ import annotations

if __name__ == "__main__":  # `python -m corevla.policy.serve`: AVX2 kernels before numpy's import, as `corevla serve`
    from corevla.runtime import pin_cpu_isa

    pin_cpu_isa()

import argparse
import asyncio
import concurrent.futures
import hmac
import http
import json
import logging
import re
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from corevla.policy import msgpack_numpy
from corevla.policy.protocol import Policy, PolicyMetadata, check_output
from corevla.types import Observation, PolicyOutput

log = logging.getLogger("corevla.serve")

PROTOCOL = "corevla-openpi/1"
CONTROL_KEY = "corevla_control"
CONTROL_OPS = ("reset", "get_rng_state", "set_rng_state", "metadata")
OBS_KEYS = ("images", "state")
EXTENSION_KEYS = ("prompt", "samples", "noise_seed", "noise_state", "want_latent")
TORCH_GENERATOR_STATE_BYTES = 5056  # torch CPU (mt19937) generator state
_ERROR_RE = re.compile(r"^corevla-serve error \[([a-z_]+)\]: (.*)$", re.S)


@dataclass(frozen=True)
class ServeLimits:
    """Bounds on what one peer may send; everything above is refused with a clear error."""

    max_frame_bytes: int = 64 * 1024 * 1024  # websocket message; above it: close 1009
    max_array_bytes: int = 32 * 1024 * 1024  # one array; above it: error frame
    max_samples: int = 64  # K
    max_prompt_chars: int = 4096
    max_connections: int = 16  # above it: HTTP 503 at the handshake

    def to_dict(self) -> dict:
        return dict(self.__dict__)


class RequestError(ValueError):
    """A request the server refuses; ``code`` names the rule it broke."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


def error_frame(code: str, message: str) -> str:
    return f"corevla-serve error [{code}]: {message}"


def parse_error_frame(text: str) -> tuple[str, str]:
    """Split an error frame into (code, message); foreign text gives ("unknown", text)."""
    m = _ERROR_RE.match(text)
    return (m.group(1), m.group(2)) if m else ("unknown", text)


# ----------------------------------------------------------------------------- wire format


def observation_to_request(
    obs: Observation,
    prompt: str,
    samples: int | None = None,
    *,
    noise_seed: int | None = None,
    noise_state: bytes | None = None,
    want_latent: bool = False,
) -> dict:
    """The request dict for one query (plain openpi keys plus the extension keys used)."""
    req: dict = {
        "images": {k: np.asarray(v) for k, v in obs.images.items()},
        "state": np.asarray(obs.state),
        "prompt": prompt,
    }
    if samples is not None:
        req["samples"] = int(samples)
    if noise_seed is not None:
        req["noise_seed"] = int(noise_seed)
    if noise_state is not None:
        req["noise_state"] = bytes(noise_state)
    if want_latent:
        req["want_latent"] = True
    return req


@dataclass(frozen=True)
class InferRequest:
    obs: Observation
    prompt: str
    samples: int
    noise_seed: int | None
    noise_state: bytes | None
    want_latent: bool
    plain: bool  # no extension key but prompt: answer like openpi


def _int_field(req: dict, key: str, lo: int, hi: int) -> int:
    v = req[key]
    if isinstance(v, np.generic) and v.dtype.kind in "iu":
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int):
        raise RequestError("bad_request", f"{key!r} must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise RequestError("bad_request", f"{key!r} must lie in [{lo}, {hi}], got {v}")
    return v


def parse_request(
    req, meta: PolicyMetadata, limits: ServeLimits, default_prompt: str | None = None
) -> InferRequest:
    """Check one decoded request against the policy metadata; raise RequestError if wrong."""
    if not isinstance(req, dict):
        raise RequestError(
            "bad_request", f"a request must be a map (dict), got {type(req).__name__}"
        )
    bad_keys = [k for k in req if not isinstance(k, str)]
    if bad_keys:
        raise RequestError("bad_request", f"request keys must be strings, got {bad_keys[:3]!r}")
    unknown = sorted(set(req) - set(OBS_KEYS) - set(EXTENSION_KEYS))
    if unknown:
        raise RequestError(
            "bad_request",
            f"unknown request keys {unknown[:8]}; accepted: {list(OBS_KEYS + EXTENSION_KEYS)} "
            f"or {CONTROL_KEY!r}",
        )
    for k in OBS_KEYS:
        if k not in req:
            raise RequestError("bad_request", f"request lacks {k!r}; see docs/serving.md")

    images = req["images"]
    if not isinstance(images, dict):
        raise RequestError("bad_request", f"'images' must map camera name to array, got {type(images).__name__}")
    want_keys = set(meta.image_keys)
    if set(images) != want_keys:
        raise RequestError(
            "bad_request",
            f"'images' has cameras {sorted(map(str, images))}, policy {meta.name!r} expects "
            f"{sorted(want_keys)}",
        )
    h, w = meta.image_size
    for cam, img in images.items():
        if not isinstance(img, np.ndarray):
            raise RequestError("bad_request", f"image {cam!r} must be an array, got {type(img).__name__}")
        if img.dtype != np.uint8 or img.shape != (h, w, 3):
            raise RequestError(
                "bad_request",
                f"image {cam!r} is {img.dtype} {img.shape}; policy {meta.name!r} expects "
                f"uint8 {(h, w, 3)} RGB",
            )

    state = req["state"]
    if not isinstance(state, np.ndarray):
        raise RequestError("bad_request", f"'state' must be an array, got {type(state).__name__}")
    if state.dtype.kind not in "iuf" or state.shape != (meta.state_dim,):
        raise RequestError(
            "bad_request",
            f"'state' is {state.dtype} {state.shape}; policy {meta.name!r} expects a real "
            f"vector of shape ({meta.state_dim},)",
        )
    if not np.all(np.isfinite(state)):
        raise RequestError("bad_request", "'state' holds NaN or infinite values")

    prompt = req.get("prompt", default_prompt)
    if prompt is None:
        raise RequestError("bad_request", "request lacks 'prompt' (and the server has no --default-prompt)")
    if not isinstance(prompt, str):
        raise RequestError("bad_request", f"'prompt' must be a string, got {type(prompt).__name__}")
    if len(prompt) > limits.max_prompt_chars:
        raise RequestError(
            "too_large", f"'prompt' has {len(prompt)} characters, above the limit of {limits.max_prompt_chars}"
        )

    samples = _int_field(req, "samples", 1, limits.max_samples) if "samples" in req else 1
    seed = _int_field(req, "noise_seed", 0, 2**63 - 1) if "noise_seed" in req else None
    noise_state = req.get("noise_state")
    if noise_state is not None:
        if seed is not None:
            raise RequestError("bad_request", "send 'noise_seed' or 'noise_state', not both")
        if not isinstance(noise_state, bytes) or len(noise_state) != TORCH_GENERATOR_STATE_BYTES:
            raise RequestError(
                "bad_request",
                f"'noise_state' must be the {TORCH_GENERATOR_STATE_BYTES} bytes of "
                "torch.Generator().get_state() (a CPU generator)",
            )
    want_latent = req.get("want_latent", False)
    if not isinstance(want_latent, bool):
        raise RequestError("bad_request", f"'want_latent' must be true or false, got {type(want_latent).__name__}")
    if want_latent and meta.latent_dim == 0:
        raise RequestError("bad_request", f"policy {meta.name!r} exposes no suffix latent (latent_dim=0)")

    # writable copies: frames decode to read-only views, and policies may write in place
    obs = Observation(images={k: np.array(v) for k, v in images.items()}, state=np.array(state))
    plain = not any(k in req for k in EXTENSION_KEYS if k != "prompt")
    return InferRequest(obs, prompt, samples, seed, noise_state, want_latent, plain)


# ----------------------------------------------------------------------------- server


def metadata_frame(policy: Policy, limits: ServeLimits) -> dict:
    """The frame sent on connect: openpi clients read it as a plain dict."""
    return {
        "protocol": PROTOCOL,
        "policy": policy.metadata.to_dict(),
        "extension_keys": list(EXTENSION_KEYS),
        "control_ops": list(CONTROL_OPS),
        "limits": limits.to_dict(),
    }


class PolicyServer:
    """One :class:`Policy` behind a websocket; inference serialized on one worker thread."""

    def __init__(
        self,
        policy: Policy,
        host: str = "127.0.0.1",
        port: int = 0,
        api_key: str | None = None,
        limits: ServeLimits = ServeLimits(),
        default_prompt: str | None = None,
    ):
        if api_key is not None and not api_key:
            raise ValueError("api_key must be a non-empty string or None")
        self.policy = policy
        self.host = host
        self.port = port
        self.limits = limits
        self.default_prompt = default_prompt
        self._api_key = api_key
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="corevla-infer")
        self._n_conn = 0
        self._meta_bytes = msgpack_numpy.packb(metadata_frame(policy, limits))
        self._server = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.stats = {"requests": 0, "answered": 0, "errors": 0, "refused_handshakes": 0}

    # -- handshake: health check, connection cap, API key
    def _process_request(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._n_conn >= self.limits.max_connections:
            self.stats["refused_handshakes"] += 1
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                f"corevla serve: {self._n_conn} connections already open "
                f"(limit {self.limits.max_connections}); retry later\n",
            )
        if self._api_key is not None:
            got = request.headers.get("Authorization", "")
            want = f"Api-Key {self._api_key}"
            if not hmac.compare_digest(got.encode(), want.encode()):
                self.stats["refused_handshakes"] += 1
                log.warning("refused %s: missing or wrong API key", connection.remote_address)
                return connection.respond(
                    http.HTTPStatus.UNAUTHORIZED,
                    "corevla serve: missing or wrong API key; send the header "
                    "'Authorization: Api-Key <key>' (openpi: WebsocketClientPolicy(api_key=...))\n",
                )
        return None

    async def _handler(self, ws):
        import websockets

        self._n_conn += 1
        peer = ws.remote_address
        log.info("connection from %s", peer)
        loop = asyncio.get_running_loop()
        try:
            await ws.send(self._meta_bytes)
            async for message in ws:
                self.stats["requests"] += 1
                try:
                    reply = await self._answer(message, loop)
                    self.stats["answered"] += 1
                except RequestError as e:
                    self.stats["errors"] += 1
                    log.info("refused request from %s: [%s] %s", peer, e.code, e)
                    reply = error_frame(e.code, str(e))
                except Exception as e:  # the policy failed: report it, keep serving
                    self.stats["errors"] += 1
                    log.exception("policy error for %s", peer)
                    reply = error_frame("policy_error", f"{type(e).__name__}: {e}")
                await ws.send(reply)
        except websockets.ConnectionClosed:
            pass
        finally:
            self._n_conn -= 1
            log.info("connection from %s closed", peer)

    async def _answer(self, message, loop) -> bytes:
        if isinstance(message, str):
            raise RequestError("bad_frame", "expected a binary msgpack frame, got a text frame")
        try:
            req = msgpack_numpy.unpackb(message, max_array_bytes=self.limits.max_array_bytes)
        except msgpack_numpy.DecodeError as e:
            code = "too_large" if "limit" in str(e) else "bad_frame"
            raise RequestError(code, str(e)) from None
        if isinstance(req, dict) and CONTROL_KEY in req:
            out = await loop.run_in_executor(self._pool, self._control, req)
        else:
            parsed = parse_request(req, self.policy.metadata, self.limits, self.default_prompt)
            out = await loop.run_in_executor(self._pool, self._infer, parsed)
        try:
            return msgpack_numpy.packb(out)
        except (TypeError, ValueError) as e:
            raise RuntimeError(f"policy output could not be encoded: {e}") from None

    def _infer(self, r: InferRequest) -> dict:
        import torch

        noise = r.noise_seed
        gen = None
        if r.noise_state is not None:
            gen = torch.Generator()
            try:
                gen.set_state(torch.frombuffer(bytearray(r.noise_state), dtype=torch.uint8))
            except RuntimeError as e:
                raise RequestError("bad_request", f"'noise_state' is not a valid generator state: {e}") from None
            noise = gen
        t0 = time.perf_counter()
        out: PolicyOutput = self.policy.infer(r.obs, r.prompt, r.samples, noise)
        infer_ms = (time.perf_counter() - t0) * 1e3
        meta = self.policy.metadata
        check_output(out, meta, r.samples)
        actions = np.asarray(out.actions)
        resp = {"actions": actions[0], "server_timing": {"infer_ms": infer_ms}}
        if not r.plain:
            resp["actions_samples"] = actions
        if r.want_latent:
            if out.latent is None:
                raise RuntimeError(f"policy {meta.name!r} returned no latent although latent_dim > 0")
            resp["latent"] = np.asarray(out.latent)
        if gen is not None:
            resp["noise_state"] = gen.get_state().numpy().tobytes()
        return resp

    def _control(self, req: dict) -> dict:
        op = req[CONTROL_KEY]
        if op not in CONTROL_OPS:
            raise RequestError("bad_request", f"{CONTROL_KEY!r} must be one of {list(CONTROL_OPS)}, got {op!r:.60}")
        allowed = {CONTROL_KEY, "seed", "rng_state"}
        if set(req) - allowed:
            raise RequestError("bad_request", f"control request has unknown keys {sorted(map(str, set(req) - allowed))[:8]}")
        if op == "reset":
            seed = _int_field(req, "seed", 0, 2**63 - 1) if req.get("seed") is not None else None
            self.policy.reset(seed)
            return {"ok": True}
        if op == "get_rng_state":
            return {"ok": True, "rng_state": bytes(self.policy.get_rng_state())}
        if op == "set_rng_state":
            state = req.get("rng_state")
            if not isinstance(state, bytes):
                raise RequestError("bad_request", "'rng_state' must be bytes from get_rng_state")
            try:
                self.policy.set_rng_state(state)
            except (ValueError, RuntimeError) as e:
                raise RequestError("bad_request", f"'rng_state' was refused by the policy: {e}") from None
            return {"ok": True}
        return metadata_frame(self.policy, self.limits)

    # -- running
    async def serve(self, started: "concurrent.futures.Future | None" = None, stop: asyncio.Event | None = None):
        """Serve until ``stop`` is set (or forever); ``started`` receives the bound port."""
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        async with serve(
            self._handler,
            self.host,
            self.port,
            compression=None,
            max_size=self.limits.max_frame_bytes,
            max_queue=4,
            process_request=self._process_request,
            server_header=None,
        ) as server:
            self._server = server
            self.port = next(iter(server.sockets)).getsockname()[1]
            if started is not None:
                started.set_result(self.port)
            if stop is None:
                await server.serve_forever()
            else:
                await stop.wait()
        self._pool.shutdown(wait=True)

    def start_in_thread(self) -> "ServerThread":
        """Run the server on a daemon thread (tests, benchmarks); returns a handle with .port."""
        return ServerThread(self)


class ServerThread:
    """A :class:`PolicyServer` on its own event loop thread; ``close()`` stops it."""

    def __init__(self, server: PolicyServer, timeout_s: float = 30.0):
        self.server = server
        started: concurrent.futures.Future = concurrent.futures.Future()
        self._loop = asyncio.new_event_loop()
        self._stop = None

        def run():
            asyncio.set_event_loop(self._loop)
            self._stop = asyncio.Event()
            try:
                self._loop.run_until_complete(server.serve(started, self._stop))
            except BaseException as e:  # surface bind errors to the caller
                if not started.done():
                    started.set_exception(e)

        self._thread = threading.Thread(target=run, name="corevla-serve", daemon=True)
        self._thread.start()
        self.port: int = started.result(timeout=timeout_s)
        self.uri = f"ws://{server.host}:{self.port}"

    def close(self) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(timeout=30)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def start_server_process(args: list[str], python: str | None = None, env: dict | None = None,
                         timeout_s: float = 300.0):
    """Start ``python -m corevla.policy.serve ARGS`` and wait until it listens.

    Returns ``(process, port)``. Lines the policy prints before the server's own ready
    line are skipped; later output is drained on a thread so the pipe never fills.
    """
    import subprocess

    cmd = [python or sys.executable, "-m", "corevla.policy.serve", *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    seen: list[str] = []
    timer = threading.Timer(timeout_s, proc.kill)
    timer.start()
    try:
        for line in proc.stdout:
            if line.startswith("corevla serve: ") and " on ws://" in line:
                port = int(line.strip().rsplit(":", 1)[1])
                break
            seen.append(line)
        else:
            raise RuntimeError(
                f"server exited before listening (code {proc.wait()}): {' '.join(cmd)}\n"
                f"{''.join(seen)[-2000:]}{proc.stderr.read()[-4000:]}"
            )
    finally:
        timer.cancel()
    for stream in (proc.stdout, proc.stderr):
        threading.Thread(target=lambda f=stream: [None for _ in f], daemon=True).start()
    return proc, port


# ----------------------------------------------------------------------------- CLI


def _parse_option(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--option wants KEY=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        return k, json.loads(v)
    except json.JSONDecodeError:
        return k, v


def _int_in(lo: int, hi: int | None = None):
    """An argparse type: a whole number in [lo, hi] (no upper bound when ``hi`` is None)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = None
        if v is None or v < lo or (hi is not None and v > hi):
            span = f"from {lo} to {hi}" if hi is not None else f">= {lo}"
            raise argparse.ArgumentTypeError(f"want a whole number {span}, got {text!r}")
        return v
    return parse


def _positive_mb(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = 0.0
    if not v > 0:
        raise argparse.ArgumentTypeError(f"want a size in MiB above 0, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="corevla serve",
        description="Serve a policy over openpi's websocket protocol with CoRe's extension keys.",
    )
    p.add_argument("--policy", required=True, help="registered name, module:factory, file.py:factory or a LeRobot checkpoint folder")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback; 0.0.0.0 exposes it to the network)")
    p.add_argument("--port", type=_int_in(0, 65535), default=8000, help="TCP port; 0 picks a free one (printed on start)")
    p.add_argument("--api-key", default=None, help="require 'Authorization: Api-Key <key>' on connect")
    p.add_argument("--option", action="append", type=_parse_option, default=[], metavar="KEY=VALUE",
                   help="keyword for the policy factory (VALUE parsed as JSON when it parses); repeatable")
    p.add_argument("--default-prompt", default=None, help="prompt used when a request carries none")
    p.add_argument("--threads", type=_int_in(1), default=None, help="torch.set_num_threads for inference")
    p.add_argument("--max-frame-mb", type=_positive_mb, default=ServeLimits.max_frame_bytes / 2**20)
    p.add_argument("--max-array-mb", type=_positive_mb, default=ServeLimits.max_array_bytes / 2**20)
    p.add_argument("--max-samples", type=_int_in(1), default=ServeLimits.max_samples)
    p.add_argument("--max-connections", type=_int_in(1), default=ServeLimits.max_connections)
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv=None) -> int:
    """``corevla serve``: load a policy by name or path and serve it until interrupted."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    if args.api_key is None and args.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("serving on %s without an API key: anyone who reaches the port can drive the policy", args.host)
    from corevla.policy.registry import PolicySpecError, load_policy

    try:
        policy = load_policy(args.policy, **dict(args.option))
    except PolicySpecError as e:
        raise SystemExit(f"corevla serve: {e}") from None
    limits = ServeLimits(
        max_frame_bytes=int(args.max_frame_mb * 2**20),
        max_array_bytes=int(args.max_array_mb * 2**20),
        max_samples=args.max_samples,
        max_connections=args.max_connections,
    )
    server = PolicyServer(policy, args.host, args.port, args.api_key, limits, args.default_prompt)

    async def run():
        started = concurrent.futures.Future()
        task = asyncio.ensure_future(server.serve(started))
        while not started.done() and not task.done():
            await asyncio.sleep(0.01)
        if task.done():
            await task  # raises the bind error
        print(f"corevla serve: {policy.metadata.name} on ws://{args.host}:{started.result()}", flush=True)
        await task

    try:
        asyncio.run(run())
    except KeyboardInterrupt:
        pass
    except OSError as e:  # the bind: port taken, or an address this machine does not have
        raise SystemExit(f"corevla serve: cannot listen on {args.host}:{args.port}: {e.strerror or e}; "
                         "pick another --port (0 picks a free one) or --host") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
