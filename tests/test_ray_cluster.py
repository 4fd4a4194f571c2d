"""The ray backend beyond one process: a private local Ray on the loopback, a real two-node
cluster (``ray.cluster_utils.Cluster``: a head and a worker node of one CPU each, all on
127.0.0.1) joined by its address, the policy shipped through the object store, Ctrl-C, a
policy that fails to load on a worker, and addresses that cannot be joined (refused within
seconds, before ``ray.init`` would retry them for minutes).

Every Ray here listens on 127.0.0.1 only (asserted): Ray replaces a node address of 127.0.0.1
by the machine's reachable one unless its multi-node support is off, which the cluster's
environment turns off (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, and the constant it was read
into) and :func:`geoaac_gym.harness.backends.run_units` does itself for a local Ray. The
tests of an unreachable address never leave the loopback either: a non-loopback address is
one that Ray would dial, and :func:`blocked_beyond_loopback` refuses it as a sandbox or a
firewall would.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import socket
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch
from tiny_policies import saved_random_policy

from geoaac_gym import cli
from geoaac_gym.harness import backends, rundir
from geoaac_gym.harness.evaluation import TIMING_FIELDS
from geoaac_gym.harness.sweep import SweepSpec, run_sweep, work_units
from geoaac_gym.policies import load
from geoaac_gym.policies.pretrained import fingerprint

ray = pytest.importorskip("ray")
constants = ray._private.ray_constants  # ENABLE_RAY_CLUSTER: see the module docstring

TASK = "metaworld/reach-v3"
SELECTORS = ["fixed-4", "geoaac"]
EPISODES = 3
SEED = 5
STEPS = 20
#: How a socket bound to the loopback shows (an IPv4 one on a dual-stack socket included).
LOOPBACK = {"127.0.0.1", "::ffff:127.0.0.1", "::1"}
MULTI_NODE = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"  # Ray's switch of multi-node support
#: The machine's "other address" of these tests (a documentation address; the tests' own
#: connections to it are dropped: :func:`blocked_beyond_loopback`).
OTHER_ADDRESS = "192.0.2.10"
#: What every unreachable-address message tells the user to set (after "if the ").
WHAT_TO_SET = (
    f"cluster runs on this machine, set {MULTI_NODE}=0 in every process that starts or joins "
    "it (this command included) and give its 127.0.0.1 address; else give an address this "
    "machine can reach"
)
#: Seconds within which an unreachable address must be refused.
QUICK = 10

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_spec(checkpoint: Path) -> SweepSpec:
    return SweepSpec(
        str(checkpoint), [TASK], SELECTORS, episodes=EPISODES, seed=SEED, max_episode_steps=STEPS
    )


def strip(episodes: list[dict]) -> list[dict]:
    return [{k: v for k, v in e.items() if k not in TIMING_FIELDS} for e in episodes]


def listening_addresses() -> set[str]:
    """The addresses that this process and its descendants (Ray's GCS, raylets, agents,
    workers) listen on."""
    import psutil

    found = set()
    me = psutil.Process()
    for process in [me, *me.children(recursive=True)]:
        try:
            connections = process.net_connections(kind="inet")
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        found |= {c.laddr.ip for c in connections if c.status == psutil.CONN_LISTEN}
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def blocked_beyond_loopback(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, int]]:
    """Python's TCP connections to a non-loopback address (or to a port of
    ``blocked``, the list returned) time out at once, as where a sandbox or a firewall drops
    them."""
    connect = socket.create_connection
    blocked: list[tuple[str, int]] = []

    def dropped(address, *args, **kwargs):
        if address[0] not in LOOPBACK or tuple(address) in blocked:
            raise TimeoutError("timed out")
        return connect(address, *args, **kwargs)

    monkeypatch.setattr(socket, "create_connection", dropped)
    return blocked


@pytest.fixture
def no_ray_init(monkeypatch):
    """``ray.init`` fails the test at once: a check that lets an unreachable address through
    would leave ``ray.init`` retrying it for minutes."""

    def refused(*args, **kwargs):
        raise AssertionError(f"ray.init{args or ''}{kwargs} was called: it would block")

    monkeypatch.setattr(ray, "init", refused)


@pytest.fixture
def multi_node(monkeypatch):
    """Ray's multi-node support on in this process (Linux's default): Ray dials a
    ``127.0.0.1`` address as the machine's other address, :data:`OTHER_ADDRESS` here."""
    monkeypatch.delenv(MULTI_NODE, raising=False)
    monkeypatch.setattr(constants, "ENABLE_RAY_CLUSTER", True)
    monkeypatch.setattr(
        ray._private.services, "node_ip_address_from_perspective", lambda *a: OTHER_ADDRESS
    )


@pytest.fixture
def loopback_driver(monkeypatch):
    """Ray's multi-node support off in this process: Ray dials ``127.0.0.1`` as it is."""
    monkeypatch.setattr(constants, "ENABLE_RAY_CLUSTER", False)


@pytest.fixture
def listener():
    """A port on 127.0.0.1 that accepts connections (nothing beyond: no Ray)."""
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        yield server.getsockname()[1]


def wait_for_free_cpus(address: str, cpus: float, timeout: float = 30.0) -> float:
    """Join the cluster at ``address`` and wait until ``cpus`` CPUs are free (our killed
    actors give theirs back within moments); the CPUs free at the end."""
    ray.init(address=address, log_to_driver=False)
    try:
        deadline = time.monotonic() + timeout
        while (free := ray.available_resources().get("CPU", 0)) < cpus:
            if time.monotonic() > deadline:
                break
            time.sleep(0.2)
        return free
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return saved_random_policy(tmp_path_factory.mktemp("policy") / "ckpt", TASK)


@pytest.fixture(scope="module")
def reference(checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The in-process sweep: its records and ``run.json``."""
    run_dir = tmp_path_factory.mktemp("inprocess") / "run"
    episodes = strip(run_sweep(make_spec(checkpoint), run_dir))
    assert len({e["episode_return"] for e in episodes}) == len(episodes)  # all different
    return {"episodes": episodes, "run": json.loads((run_dir / rundir.RUN_FILE).read_text())}


@pytest.fixture(scope="module")
def cluster():
    """A Ray cluster of two nodes (head + worker, one CPU each) on 127.0.0.1, in a private
    Ray temp dir (no other Ray on this machine sees it, and ``ray.init()`` elsewhere does not
    find it); shut down at the end."""
    from ray.cluster_utils import Cluster

    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths live there
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("RAY_TMPDIR", temp)
        patch.setenv(MULTI_NODE, "0")  # for the processes the nodes start
        patch.setenv("RAY_NODE_IP_ADDRESS", "127.0.0.1")  # the project's rule; Ray 2.61 ignores it
        patch.delenv("RAY_ADDRESS", raising=False)
        patch.setattr(constants, "ENABLE_RAY_CLUSTER", False)  # for this process (the driver)
        head = {"num_cpus": 1, "node_ip_address": "127.0.0.1", "include_dashboard": False}
        # No token: it would be written to ~/.ray; nothing listens beyond the loopback.
        nodes = Cluster(initialize_head=True, head_node_args=head, enable_token_auth=False)
        try:
            nodes.add_node(num_cpus=1, node_ip_address="127.0.0.1")
            nodes.wait_for_nodes()
            yield nodes
        finally:
            nodes.shutdown()
            shutil.rmtree(temp, ignore_errors=True)


# --- the policy the workers load (no Ray) ----------------------------------------------------


def test_a_shipped_checkpoint_loads_without_its_directory(checkpoint, tmp_path):
    copy = shutil.copytree(checkpoint, tmp_path / "ckpt")
    source = backends.policy_source(copy)
    shutil.rmtree(copy)  # the directory exists on the driver only
    assert source.files is not None and source.sha256 == fingerprint(checkpoint)
    shipped, saved = source.load().model, load(str(checkpoint)).model
    assert shipped.config == saved.config
    ours, theirs = shipped.state_dict(), saved.state_dict()
    assert list(ours) == list(theirs)
    assert all(torch.equal(ours[name], theirs[name]) for name in ours)
    with pytest.raises(ValueError, match=r"the shipped config.json has sha256 \w+\.\.\., not 0"):
        dataclasses.replace(source, sha256="0" * 64).load()


def test_a_bundled_policy_is_shipped_by_name_and_checked():
    source = backends.policy_source("metaworld-mt10")
    assert source.files is None and source.sha256 == fingerprint("metaworld-mt10")
    with pytest.raises(ValueError, match="install the same geoaac-gym version on every node"):
        dataclasses.replace(source, sha256="0" * 64).load()


# --- addresses -------------------------------------------------------------------------------


def test_the_address_is_the_argument_else_ray_address(monkeypatch):
    monkeypatch.setenv("RAY_ADDRESS", "10.1.2.3:6379")
    assert backends.ray_address() == "10.1.2.3:6379"
    assert backends.ray_address("auto") == "auto"
    assert backends.ray_address("local") is None  # a private local Ray, RAY_ADDRESS or not
    monkeypatch.delenv("RAY_ADDRESS")
    assert backends.ray_address() is None


@pytest.mark.parametrize(
    ("address", "problem"),
    [
        ("garbage", "not an address; give the head's host:port"),
        ("head:port", "not an address"),
        (None, "nothing answers at 127.0.0.1:{port} (Connection refused); if the " + WHAT_TO_SET),
        ("ray://127.0.0.1:{port}", "nothing answers at 127.0.0.1:{port}"),
    ],
)
def test_a_bad_address_is_a_quick_clear_error(
    checkpoint, monkeypatch, loopback_driver, address, problem
):
    port = free_port()
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{port}")
    spec, units = make_spec(checkpoint), work_units(make_spec(checkpoint), set(), 3)
    address = None if address is None else address.format(port=port)
    tried = address or f"127.0.0.1:{port}"
    message = f"--ray-address/RAY_ADDRESS {tried}: {problem.format(port=port)}"
    started = time.monotonic()
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        backends.run_units("ray", None, spec, units, 2, print, ray_address=address)
    assert time.monotonic() - started < QUICK and not ray.is_initialized()


def test_a_loopback_address_ray_dials_elsewhere_is_refused_at_once(
    checkpoint, monkeypatch, multi_node, no_ray_init, listener
):
    # The cluster listens on 127.0.0.1 only; this process, its multi-node support on, would
    # dial the machine's other address, which the sandbox blocks: ray.init would hang there.
    blocked_beyond_loopback(monkeypatch)
    spec, units = make_spec(checkpoint), work_units(make_spec(checkpoint), set(), 3)
    address = f"127.0.0.1:{listener}"
    started = time.monotonic()
    with pytest.raises(ValueError) as raised:
        backends.run_units("ray", None, spec, units, 1, print, ray_address=address)
    assert time.monotonic() - started < QUICK
    assert str(raised.value).startswith(
        f"--ray-address/RAY_ADDRESS {address}: nothing answers at {OTHER_ADDRESS}:{listener} "
        f"(timed out); Ray dials 127.0.0.1 as this machine's other address, {OTHER_ADDRESS}, "
        f"while its multi-node support is on; if the {WHAT_TO_SET}"
    )


def test_auto_with_a_stale_cluster_file_is_refused_at_once(
    checkpoint, monkeypatch, loopback_driver, no_ray_init
):
    # Ray reads the address of "auto" from $RAY_TMPDIR/ray/ray_current_cluster: here that of a
    # cluster that has stopped (nothing listens there).
    temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
    try:
        monkeypatch.setenv("RAY_TMPDIR", str(temp))
        monkeypatch.delenv("RAY_ADDRESS", raising=False)
        stale = temp / "ray" / "ray_current_cluster"
        stale.parent.mkdir()
        port = free_port()
        stale.write_text(f"127.0.0.1:{port}")
        spec, units = make_spec(checkpoint), work_units(make_spec(checkpoint), set(), 3)
        started = time.monotonic()
        with pytest.raises(ValueError) as raised:
            backends.run_units("ray", None, spec, units, 1, print, ray_address="auto")
        assert time.monotonic() - started < QUICK
    finally:
        shutil.rmtree(temp, ignore_errors=True)
    assert str(raised.value).startswith(
        f"--ray-address/RAY_ADDRESS auto: nothing answers at 127.0.0.1:{port} (Connection "
        f"refused); 'auto' found 127.0.0.1:{port} in {stale}, the file of the last cluster "
        f"`ray start` started here (has it stopped?); if the " + WHAT_TO_SET
    )


def test_cli_ray_address(checkpoint, tmp_path, capsys, monkeypatch, loopback_driver):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    port = free_port()
    base = ["sweep", "--policy", str(checkpoint), "--task", TASK, "--selector", "fixed-4"]
    base += ["--episodes", "1", "--max-episode-steps", "5", "--out", str(tmp_path / "run")]
    assert cli.main([*base, "--ray-address", "auto"]) == 2
    assert "--ray-address auto needs --backend ray" in capsys.readouterr().err

    status = cli.main([*base, "--backend", "ray", "--ray-address", f"127.0.0.1:{port}"])
    err = capsys.readouterr().err
    assert status == 2, err
    assert f"--ray-address/RAY_ADDRESS 127.0.0.1:{port}: nothing answers at" in err
    assert WHAT_TO_SET in err
    assert "Traceback" not in err
    assert "RAY_ADDRESS" not in os.environ
    assert not (tmp_path / "run").exists()  # nothing written: the run directory is removed


def test_cli_passes_ray_address_down_and_leaves_the_environment(
    checkpoint, tmp_path, capsys, monkeypatch
):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(backends, "check_ray_address", lambda address: None)  # no cluster here
    seen = {}

    def sweep(spec, out, **options):
        seen.update(options, environment=os.environ.get("RAY_ADDRESS"))
        return []

    monkeypatch.setattr("geoaac_gym.cli.sweep.run_sweep", sweep)
    command = ["sweep", "--policy", str(checkpoint), "--task", TASK, "--selector", "fixed-4"]
    command += ["--out", str(tmp_path / "run"), "--backend", "ray", "--ray-address", "h:6379"]
    assert cli.main(command) == 0, capsys.readouterr().err
    assert seen["backend"] == "ray" and seen["ray_address"] == "h:6379"
    assert seen["environment"] is None  # an argument, not RAY_ADDRESS


def test_run_json_records_the_ray_address(checkpoint, tmp_path, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    spec, run_dir = make_spec(checkpoint), tmp_path / "run"
    run_sweep(spec, run_dir)  # in-process: the ray runs below have nothing left to run
    run = json.loads((run_dir / rundir.RUN_FILE).read_text())
    assert "ray_address" not in run
    for address, recorded in [("10.1.2.3:6379", "10.1.2.3:6379"), (None, "local")]:
        run_sweep(spec, run_dir, backend="ray", ray_address=address)
        run = json.loads((run_dir / rundir.RUN_FILE).read_text())
        assert run["backend"] == "ray" and run["ray_address"] == recorded


# --- a local Ray -----------------------------------------------------------------------------


def test_a_local_ray_listens_on_the_loopback_only(checkpoint, reference, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.delenv(MULTI_NODE, raising=False)
    monkeypatch.setattr(constants, "ENABLE_RAY_CLUSTER", True)  # Ray's default on Linux
    spec = make_spec(checkpoint)
    unit = work_units(spec, set(), EPISODES)[0]  # one unit, one worker: the start is the cost
    episodes, listening = [], []

    def emit(new: list[dict]) -> None:
        episodes.extend(new)
        listening.append(listening_addresses())  # while Ray runs

    backends.run_units("ray", None, spec, [unit], 1, emit)
    expected = [e for e in reference["episodes"] if e["method"] == unit.method]
    assert strip(episodes) == expected and len(expected) == EPISODES
    assert listening[0] and listening[0] <= LOOPBACK, listening[0]
    assert constants.ENABLE_RAY_CLUSTER is True  # restored
    assert not ray.is_initialized()


# --- a two-node cluster ----------------------------------------------------------------------


def test_a_two_node_cluster_gives_the_in_process_records(
    cluster, checkpoint, reference, tmp_path, monkeypatch
):
    copy = shutil.copytree(checkpoint, tmp_path / "ckpt")
    shipped = []

    def ship_then_delete(policy):
        # The workers must never read the driver's directory: it is gone before they start.
        shipped.append(real(policy))
        shutil.rmtree(policy)
        return shipped[-1]

    real = backends.policy_source
    monkeypatch.setattr(backends, "policy_source", ship_then_delete)
    free_cpus, listening = [], []

    def progress(episode: dict) -> None:
        free_cpus.append(ray.available_resources().get("CPU", 0))
        listening or listening.append(listening_addresses())

    episodes = run_sweep(
        make_spec(copy), tmp_path / "run", backend="ray", workers=2, block_size=2,
        ray_address=cluster.address, progress=progress,
    )  # fmt: skip  # the sweep's options two to a line
    assert not copy.exists() and shipped[0].files is not None
    assert strip(episodes) == reference["episodes"]  # every field exact, returns included
    run = json.loads((tmp_path / "run" / rundir.RUN_FILE).read_text())
    assert run["policy_sha256"] == reference["run"]["policy_sha256"]
    assert run["backend"] == "ray" and run["workers"] == 2
    assert run["ray_address"] == cluster.address
    # Both CPUs held by our two actors at once: one actor on each node.
    assert min(free_cpus) == 0
    assert listening[0] and listening[0] <= LOOPBACK, listening[0]
    assert not ray.is_initialized()  # our connection closed ...
    assert cluster.remaining_processes_alive()  # ... the cluster left running
    assert wait_for_free_cpus(cluster.address, 2) == 2  # and our actors gone


def test_ctrl_c_kills_our_actors_and_leaves_the_cluster(cluster, checkpoint, tmp_path):
    def interrupt(episode: dict) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(
            make_spec(checkpoint), tmp_path / "run", backend="ray", workers=2, block_size=1,
            ray_address=cluster.address, progress=interrupt,
        )  # fmt: skip  # the sweep's options two to a line
    written = rundir.read_episodes(tmp_path / "run" / rundir.EPISODES_FILE, duplicates="first")
    assert 1 <= len(written) < 2 * EPISODES  # stopped at the first episode handed back
    assert not ray.is_initialized()
    assert cluster.remaining_processes_alive()
    assert wait_for_free_cpus(cluster.address, 2) == 2


def test_more_workers_than_the_cluster_has_cpus_is_refused(cluster, checkpoint):
    spec = make_spec(checkpoint)
    units = work_units(spec, set(), 1)
    with pytest.raises(ValueError, match="--workers 3: the Ray cluster has 2 CPUs"):
        backends.run_units("ray", None, spec, units, 3, print, ray_address=cluster.address)
    assert not ray.is_initialized() and cluster.remaining_processes_alive()


def test_a_policy_that_fails_to_load_on_a_worker_raises_its_own_error(
    cluster, checkpoint, monkeypatch
):
    real = backends.policy_source

    def another_fingerprint(policy):  # what the workers get does not match it
        return dataclasses.replace(real(policy), sha256="0" * 64)

    monkeypatch.setattr(backends, "policy_source", another_fingerprint)
    spec = make_spec(checkpoint)
    units = work_units(spec, set(), EPISODES)
    with pytest.raises(ValueError) as raised:
        backends.run_units("ray", None, spec, units, 2, print, ray_address=cluster.address)
    assert type(raised.value) is ValueError  # not Ray's ActorDiedError or RayTaskError
    shipped = r"policy .+: the shipped config\.json has sha256 \w+\.\.\., not 0{12}\.\.\."
    assert re.fullmatch(shipped, str(raised.value)), str(raised.value)
    if sys.version_info >= (3, 11):  # where it was raised, in a note
        (note,) = raised.value.__notes__
        assert note.startswith("raised by a Ray worker: ray::") and "ip=127.0.0.1" in note
    assert not ray.is_initialized() and cluster.remaining_processes_alive()
    assert wait_for_free_cpus(cluster.address, 2) == 2


def test_a_node_that_does_not_answer_where_it_says_is_refused_at_once(
    cluster, checkpoint, monkeypatch, no_ray_init
):
    (worker,) = cluster.worker_nodes
    blocked = blocked_beyond_loopback(monkeypatch)
    blocked.append(("127.0.0.1", worker.node_manager_port))
    spec = make_spec(checkpoint)
    units = work_units(spec, set(), EPISODES)
    started = time.monotonic()
    with pytest.raises(ValueError) as raised:
        backends.run_units("ray", None, spec, units, 1, print, ray_address=cluster.address)
    assert time.monotonic() - started < QUICK
    assert str(raised.value).startswith(
        f"--ray-address/RAY_ADDRESS {cluster.address}: nothing answers at "
        f"127.0.0.1:{worker.node_manager_port} (timed out): a node of the Ray cluster at "
        f"{cluster.address} advertises it; if the {WHAT_TO_SET}"
    )


def test_cli_refuses_a_cluster_it_would_dial_elsewhere_at_once(
    cluster, checkpoint, tmp_path, capsys, monkeypatch, multi_node, no_ray_init
):
    # The case: the cluster on 127.0.0.1, this process without the multi-node switch.
    blocked_beyond_loopback(monkeypatch)
    command = ["sweep", "--policy", str(checkpoint), "--task", TASK, "--selector", "fixed-4"]
    command += ["--out", str(tmp_path / "run"), "--backend", "ray"]
    monkeypatch.setenv("RAY_ADDRESS", cluster.address)
    started = time.monotonic()
    status = cli.main(command)
    seconds = time.monotonic() - started
    err = capsys.readouterr().err
    assert status == 2, err
    assert seconds < QUICK
    port = cluster.address.rsplit(":", 1)[1]
    assert (
        f"--ray-address/RAY_ADDRESS {cluster.address}: nothing answers at "
        f"{OTHER_ADDRESS}:{port} (timed out); Ray dials 127.0.0.1 as this machine's other "
        f"address, {OTHER_ADDRESS}, while its multi-node support is on; if the {WHAT_TO_SET}"
    ) in " ".join(err.split())
