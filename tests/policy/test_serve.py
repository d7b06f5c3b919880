"""corevla serve: the real openpi client, bit-identical round trips, errors, auth, limits."""

from __future__ import annotations

import threading
import urllib.request

import numpy as np
import pytest
import torch
import toy_policy as toy_module
from toy_policy import TOY_SPEC, start_server_process
from openpi_client.websocket_client_policy import WebsocketClientPolicy  # unmodified openpi-client 0.1.2
from websockets.exceptions import ConnectionClosedError, InvalidStatus

from corevla.policy import msgpack_numpy
from corevla.policy.protocol import Policy
from corevla.policy.registry import load_policy
from corevla.policy.remote import RemotePolicy, RemotePolicyError, connect_sync
from corevla.policy.serve import PolicyServer, ServeLimits, main, parse_error_frame

torch.set_num_threads(1)
PROMPT = "put the red cube in the left bin"


@pytest.fixture
def toy():
    return toy_module
# openpi-client 0.1.2 calls websockets' connect() the pre-17 way; that is its warning, not ours.
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")


@pytest.fixture
def served(toy):
    """A toy policy served on a thread, and an identical second copy to run in process."""
    policy = toy.make_policy(seed=3)
    with PolicyServer(policy, port=0).start_in_thread() as handle:
        yield handle, policy, toy.make_policy(seed=3)


def plain_request(obs, prompt=PROMPT):
    return {"images": dict(obs.images), "state": obs.state, "prompt": prompt}


def test_openpi_client_gets_correct_actions(served, toy):
    handle, _, reference = served
    client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
    meta = client.get_server_metadata()
    assert meta["policy"]["name"] == reference.metadata.name
    assert meta["policy"]["chunk_length"] == 8
    for i in range(3):  # the server's own sampling stream, consumed in the same order in process
        obs = toy.make_observation(reference.metadata, seed=i)
        out = client.infer(plain_request(obs))
        want = reference.infer(obs, PROMPT, samples=1).actions[0]
        assert out["actions"].shape == (8, 7) and out["actions"].dtype == np.float32
        np.testing.assert_array_equal(out["actions"], want)
        assert "actions_samples" not in out and "latent" not in out
        assert out["server_timing"]["infer_ms"] >= 0


def test_openpi_client_error_frame_then_served_again(served, toy):
    handle, _, reference = served
    client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
    obs = toy.make_observation(reference.metadata, seed=0)
    bad = plain_request(obs)
    bad["state"] = np.zeros(3, np.float32)
    with pytest.raises(RuntimeError, match=r"corevla-serve error \[bad_request\]: 'state' is float32 \(3,\)"):
        client.infer(bad)
    out = client.infer(plain_request(obs))  # same connection still answers
    np.testing.assert_array_equal(out["actions"], reference.infer(obs, PROMPT).actions[0])


def test_openpi_client_extension_keys(served, toy):
    handle, _, reference = served
    client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
    obs = toy.make_observation(reference.metadata, seed=1)
    out = client.infer({**plain_request(obs), "samples": 8, "noise_seed": 11, "want_latent": True})
    want = reference.infer(obs, PROMPT, samples=8, noise=11)
    np.testing.assert_array_equal(out["actions_samples"], want.actions)
    np.testing.assert_array_equal(out["actions"], want.actions[0])
    np.testing.assert_array_equal(out["latent"], want.latent)
    assert out["latent"].shape == (8, 32)


@pytest.mark.parametrize("samples", [1, 8])
def test_remote_bit_identical_seed(served, toy, samples):
    handle, _, reference = served
    remote = RemotePolicy(handle.uri)
    assert isinstance(remote, Policy)
    assert remote.metadata == reference.metadata
    for i in range(3):
        obs = toy.make_observation(reference.metadata, seed=10 + i)
        got = remote.infer(obs, PROMPT, samples=samples, noise=100 + i)
        want = reference.infer(obs, PROMPT, samples=samples, noise=100 + i)
        assert got.actions.shape == (samples, 8, 7)
        np.testing.assert_array_equal(got.actions, want.actions)
        np.testing.assert_array_equal(got.latent, want.latent)
    # different seeds really give different samples
    a = remote.infer(obs, PROMPT, samples=samples, noise=1).actions
    b = remote.infer(obs, PROMPT, samples=samples, noise=2).actions
    assert not np.array_equal(a, b)
    remote.close()


def test_a_server_address_loads_as_a_remote_policy(served, toy):
    """``--policy ws://HOST:PORT`` (``corevla calibrate``, tools, benchmarks): the registry connects to the server."""
    handle, _, reference = served
    remote = load_policy(handle.uri, connect_timeout_s=5.0)
    assert isinstance(remote, RemotePolicy) and remote.metadata == reference.metadata
    obs = toy.make_observation(reference.metadata, seed=5)
    got, want = remote.infer(obs, PROMPT, samples=8, noise=7), reference.infer(obs, PROMPT, samples=8, noise=7)
    np.testing.assert_array_equal(got.actions, want.actions)
    np.testing.assert_array_equal(got.latent, want.latent)
    remote.close()
    with pytest.raises(ConnectionError, match="no policy server at ws://127.0.0.1:1 after 0.5 s"):
        load_policy("ws://127.0.0.1:1", connect_timeout_s=0.5)


def test_remote_reconnects_when_the_server_comes_back(toy):
    """A server that goes away fails the request in flight with a clear ConnectionError (an
    eval stores no record for that episode); once it is back on the same port with the same
    policy, the next request connects again and answers as before."""
    reference = toy.make_policy(seed=3)
    obs = toy.make_observation(reference.metadata, seed=2)
    with PolicyServer(toy.make_policy(seed=3), port=0).start_in_thread() as handle:
        port = handle.port
        remote = RemotePolicy(handle.uri, connect_timeout_s=10.0)
        first = remote.infer(obs, PROMPT, samples=2, noise=5)
    with pytest.raises(ConnectionError, match="closed the connection during a request.*connects again"):
        remote.infer(obs, PROMPT, samples=2, noise=5)
    with PolicyServer(toy.make_policy(seed=3), port=port).start_in_thread():
        again = remote.infer(obs, PROMPT, samples=2, noise=5)
    np.testing.assert_array_equal(again.actions, first.actions)
    np.testing.assert_array_equal(first.actions, reference.infer(obs, PROMPT, samples=2, noise=5).actions)
    remote.close()
    with pytest.raises(RuntimeError, match="is closed"):
        remote.infer(obs, PROMPT)


def test_remote_generator_noise_advances_like_in_process(served, toy):
    handle, _, reference = served
    obs = toy.make_observation(reference.metadata, seed=5)
    g_remote, g_local = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
    with RemotePolicy(handle.uri) as remote:
        for _ in range(3):  # consecutive draws from one generator stay in lockstep
            got = remote.infer(obs, PROMPT, samples=4, noise=g_remote)
            want = reference.infer(obs, PROMPT, samples=4, noise=g_local)
            np.testing.assert_array_equal(got.actions, want.actions)
    assert torch.equal(g_remote.get_state(), g_local.get_state())


def test_remote_rng_state_save_restore(served, toy):
    handle, _, reference = served
    obs = toy.make_observation(reference.metadata, seed=6)
    with RemotePolicy(handle.uri) as remote:
        remote.reset(seed=42)
        reference.reset(seed=42)
        saved = remote.get_rng_state()
        assert saved == reference.get_rng_state()
        first = remote.infer(obs, PROMPT, samples=2).actions
        np.testing.assert_array_equal(first, reference.infer(obs, PROMPT, samples=2).actions)
        second = remote.infer(obs, PROMPT, samples=2).actions
        assert not np.array_equal(first, second)
        remote.set_rng_state(saved)  # CoRe's handoff: restore the stream at recovery entry
        np.testing.assert_array_equal(remote.infer(obs, PROMPT, samples=2).actions, first)
        with pytest.raises(RemotePolicyError, match=r"\[bad_request\].*rng_state"):
            remote.set_rng_state(b"\x00\x01")


def test_remote_errors_are_clear(served, toy):
    handle, _, reference = served
    obs = toy.make_observation(reference.metadata, seed=0)
    with RemotePolicy(handle.uri) as remote:
        with pytest.raises(RemotePolicyError, match=r"\[bad_request\]: 'samples' must lie in \[1, 64\], got 65") as e:
            remote.infer(obs, PROMPT, samples=65)
        assert e.value.code == "bad_request"
        wrong = type(obs)(images={"base": obs.images["base"]}, state=obs.state)
        with pytest.raises(RemotePolicyError, match=r"cameras \['base'\].*expects \['base', 'hand'\]"):
            remote.infer(wrong, PROMPT)
        with pytest.raises(TypeError, match="noise must be"):
            remote.infer(obs, PROMPT, noise="seed")
        assert remote.infer(obs, PROMPT, noise=0).actions.shape == (1, 8, 7)


def test_subprocess_server_bit_identical(toy):
    """The real entry point in its own process; actions match bit for bit across processes."""
    proc, port = start_server_process(TOY_SPEC, "--option", "seed=4")
    try:
        reference = load_policy(TOY_SPEC, seed=4)
        with RemotePolicy("127.0.0.1", port) as remote:
            for samples in (1, 8):
                obs = toy.make_observation(reference.metadata, seed=samples)
                got = remote.infer(obs, PROMPT, samples=samples, noise=77)
                want = reference.infer(obs, PROMPT, samples=samples, noise=77)
                np.testing.assert_array_equal(got.actions, want.actions)
                np.testing.assert_array_equal(got.latent, want.latent)
        health = urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10).read()
        assert health == b"OK\n"
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_api_key(toy):
    policy = toy.make_policy()
    with PolicyServer(policy, port=0, api_key="s3cret").start_in_thread() as handle:
        with pytest.raises(InvalidStatus) as e:
            WebsocketClientPolicy(host="127.0.0.1", port=handle.port, api_key="wrong")
        assert e.value.response.status_code == 401
        with pytest.raises(InvalidStatus):
            WebsocketClientPolicy(host="127.0.0.1", port=handle.port)  # no key at all
        with pytest.raises(RemotePolicyError, match="HTTP 401.*API key"):
            RemotePolicy(handle.uri, api_key="nope")
        client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port, api_key="s3cret")
        obs = toy.make_observation(policy.metadata, seed=0)
        assert client.infer(plain_request(obs))["actions"].shape == (8, 7)
        assert handle.server.stats["refused_handshakes"] == 3


def test_size_limits(toy):
    policy = toy.make_policy()
    limits = ServeLimits(max_frame_bytes=64 * 1024, max_array_bytes=4096)
    with PolicyServer(policy, port=0, limits=limits).start_in_thread() as handle:
        ws = connect_sync(handle.uri, compression=None, max_size=None)
        ws.recv()
        obs = toy.make_observation(policy.metadata, seed=0)  # 32x32x3 images are 3072 bytes
        req = plain_request(obs)
        req["state"] = np.zeros(5000, np.uint8)
        ws.send(msgpack_numpy.packb(req))
        code, msg = parse_error_frame(ws.recv(timeout=10))
        assert code == "too_large" and "5000 bytes, above the server limit of 4096" in msg
        ws.send(b"\x00" * (65 * 1024))  # above the frame limit: refused unread, close 1009
        with pytest.raises(ConnectionClosedError) as e:
            ws.recv(timeout=10)
        assert e.value.rcvd.code == 1009
        with RemotePolicy(handle.uri) as remote:  # the server is still up
            assert remote.infer(obs, PROMPT, noise=1).actions.shape == (1, 8, 7)


class GatedPolicy:
    """Wraps a real policy; ``infer`` waits on an event (to hold the worker busy)."""

    def __init__(self, inner):
        self.inner, self.metadata = inner, inner.metadata
        self.entered, self.release = threading.Event(), threading.Event()

    def infer(self, *a, **kw):
        self.entered.set()
        assert self.release.wait(timeout=30), "test never released the gate"
        return self.inner.infer(*a, **kw)

    def reset(self, seed=None):
        self.inner.reset(seed)

    def get_rng_state(self):
        return self.inner.get_rng_state()

    def set_rng_state(self, s):
        self.inner.set_rng_state(s)


def test_event_loop_not_blocked_by_inference(toy):
    """While one inference runs, other clients still get answers (health, errors, handshakes)."""
    policy = GatedPolicy(toy.make_policy())
    obs = toy.make_observation(policy.metadata, seed=0)
    with PolicyServer(policy, port=0).start_in_thread() as handle:
        busy = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        result = {}
        t = threading.Thread(target=lambda: result.setdefault("out", busy.infer(plain_request(obs))))
        t.start()
        assert policy.entered.wait(timeout=30)
        # The worker is held inside infer; the loop must still serve these:
        other = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)  # handshake + metadata
        with pytest.raises(RuntimeError, match="bad_request"):
            other.infer({"images": {}, "state": obs.state, "prompt": PROMPT})
        assert urllib.request.urlopen(f"http://127.0.0.1:{handle.port}/healthz", timeout=10).status == 200
        assert t.is_alive()  # the first request is still being served
        policy.release.set()
        t.join(timeout=30)
        assert result["out"]["actions"].shape == (8, 7)


def test_main_rejects_unknown_policy(capsys):
    with pytest.raises(SystemExit, match="corevla serve: unknown policy 'no-such-policy'.*lerobot-tiny/pi0"):
        main(["--policy", "no-such-policy", "--port", "0"])


@pytest.mark.parametrize("option, expected", [
    (["--port", "-5"], "argument --port: want a whole number from 0 to 65535, got '-5'"),
    (["--max-samples", "0"], "argument --max-samples: want a whole number >= 1, got '0'"),
    (["--max-frame-mb", "-1"], "argument --max-frame-mb: want a size in MiB above 0, got '-1'"),
])
def test_main_refuses_bad_limits_before_loading(option, expected, capsys):
    with pytest.raises(SystemExit):
        main(["--policy", "no-such-policy", *option])  # the parser answers before any policy is looked up
    assert expected in capsys.readouterr().err


def test_main_names_a_port_already_taken():
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(SystemExit, match=rf"corevla serve: cannot listen on 127.0.0.1:{port}: .*pick another --port"):
            main(["--policy", "toy_policy:make_policy", "--port", str(port), "--log-level", "WARNING"])


def test_fuzz_fast(load_benchmark):
    """A shorter run of benchmarks/fuzz_server.py: every payload answered, server intact."""
    fuzz = load_benchmark("fuzz_server")
    r = fuzz.run_fuzz(150, seed=1, progress=False)
    assert r["crashes"] == 0 and r["unclear"] == 0 and r["gaps"] == 0, r["failures"]
    assert not r["failures"], r["failures"]
    assert r["server_alive"] and r["final_request_bit_identical"]
    assert r["outcomes"].get("error_frame", 0) > 100
    assert {"refused_401", "closed_1009"} <= set(r["outcomes"])
