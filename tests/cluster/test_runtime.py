"""The Ray runtime: worker planning, an embedded token-authenticated cluster, jobs with retries."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from cluster.runtime import (
    RayConfig,
    WorkerSpec,
    init_ray,
    plan_workers,
    run_tasks,
    shutdown_ray,
)


def test_plan_one_worker_per_gpu_or_cpu():
    gpus = plan_workers(None, resources={"CPU": 16, "GPU": 4})
    assert [(s.index, s.num_gpus, s.device) for s in gpus] == [(i, 1.0, "cuda") for i in range(4)]
    assert plan_workers(2, resources={"CPU": 16, "GPU": 4})[1] == WorkerSpec(1, 8.0, 1.0, "cuda")
    assert plan_workers(None, resources={"CPU": 2, "GPU": 4})[3].num_cpus == 1.0
    half = plan_workers(None, gpu_per_worker=0.5, resources={"CPU": 16, "GPU": 2})
    assert len(half) == 4 and {s.num_gpus for s in half} == {0.5}
    cpus = plan_workers(None, resources={"CPU": 3, "GPU": 0})
    assert [(s.num_cpus, s.num_gpus, s.device) for s in cpus] == [(1.0, 0.0, "cpu")] * 3
    assert plan_workers(2, device="cpu", resources={"CPU": 8, "GPU": 8})[0].device == "cpu"


@pytest.mark.parametrize(("kwargs", "needle"), [
    (dict(num_workers=5, resources={"CPU": 16, "GPU": 4}), "gpu_per_worker"),
    (dict(num_workers=3, resources={"CPU": 2, "GPU": 0}), "need 3 CPUs"),
    (dict(num_workers=1, device="cuda", resources={"CPU": 2, "GPU": 0}), "no GPU"),
    (dict(num_workers=0, resources={"CPU": 2, "GPU": 0}), ">= 1"),
    (dict(num_workers=None, gpu_per_worker=0.0, resources={"CPU": 2, "GPU": 1}), "gpu_per_worker"),
])
def test_plan_rejects_what_does_not_fit(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        plan_workers(**kwargs)


def _square(payload: int, spec: WorkerSpec) -> tuple[int, int, str]:
    return payload * payload, os.getpid(), spec.device


def _die_once(payload: tuple[int, str], spec: WorkerSpec) -> int:
    value, marker = payload
    if value == 3 and not Path(marker).exists():
        Path(marker).write_text("died")
        os._exit(1)  # a crashing worker process, not an exception
    return value + 100


def _fail(payload: int, spec: WorkerSpec) -> int:
    if payload == 1:
        raise ValueError("bad payload 1")
    return payload


@pytest.fixture(scope="module")
def ray_cluster():
    from ray import cloudpickle

    # Ray workers cannot import this test module: ship its job functions by value.
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    info = init_ray(RayConfig(num_cpus=2))
    yield info
    shutdown_ray()


def test_embedded_cluster_is_token_authenticated_and_idempotent(ray_cluster):
    from ray._raylet import AuthenticationMode, get_authentication_mode

    assert ray_cluster["embedded"] and ray_cluster["address"] is None
    assert ray_cluster["resources"]["CPU"] == 2.0 and ray_cluster["nodes"] == 1
    assert ray_cluster["dashboard_url"] is None
    assert get_authentication_mode() == AuthenticationMode.TOKEN
    assert init_ray(RayConfig(num_cpus=2)) == ray_cluster


def test_run_tasks_in_order_on_two_workers(ray_cluster):
    specs = plan_workers(2)
    seen = []
    out = run_tasks(_square, list(range(7)), specs, desc="squares", show_progress=False,
                    on_result=lambda i, r: (seen.append(i), r[0])[1])
    assert out == [i * i for i in range(7)]
    assert sorted(seen) == list(range(7))
    pids = {r[1] for r in run_tasks(_square, list(range(6)), specs, show_progress=False)}
    assert 1 <= len(pids) <= 2 and os.getpid() not in pids
    inline = run_tasks(_square, [2, 3], specs, inline=True, show_progress=False)
    assert [r[0] for r in inline] == [4, 9] and {r[1] for r in inline} == {os.getpid()}


def test_a_job_whose_worker_died_is_rerun(ray_cluster, tmp_path):
    marker = str(tmp_path / "died")
    out = run_tasks(_die_once, [(v, marker) for v in range(5)], plan_workers(2),
                    max_retries=1, show_progress=False)
    assert out == [100, 101, 102, 103, 104]
    assert Path(marker).read_text() == "died"


def test_an_error_in_the_job_propagates_and_frees_the_workers(ray_cluster):
    import ray

    with pytest.raises(ValueError, match="bad payload 1"):
        run_tasks(_fail, [0, 1, 2], plan_workers(2), show_progress=False)
    deadline = time.time() + 20
    while ray.available_resources().get("CPU", 0) < 2 and time.time() < deadline:
        time.sleep(0.2)
    assert ray.available_resources().get("CPU", 0) == 2


def test_ctrl_c_cancels_running_jobs(tmp_path):
    started = tmp_path / "started"
    script = textwrap.dedent(f"""
        import time
        from pathlib import Path
        from cluster.runtime import RayConfig, init_ray, plan_workers, run_tasks

        def slow(payload, spec):
            Path({str(started)!r}).write_text("go")
            time.sleep(120)

        init_ray(RayConfig(num_cpus=2))
        try:
            run_tasks(slow, [0, 1, 2, 3], plan_workers(2), show_progress=False)
        except KeyboardInterrupt:
            print("interrupted cleanly", flush=True)
            raise SystemExit(130)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not started.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert started.exists(), proc.stderr.read() if proc.poll() is not None else "no start"
    t0 = time.time()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted cleanly" in out and time.time() - t0 < 60


def _reports(payload: int, spec: WorkerSpec) -> int:
    from cluster.runtime import report_progress

    time.sleep(0.3)  # past tqdm's refresh interval, so the partial count is drawn
    report_progress(2.0)
    return payload


def test_inline_jobs_advance_the_bar_as_they_go(capsys):
    out = run_tasks(_reports, [1, 2], [WorkerSpec(0, 1.0, 0.0, "cpu")], inline=True,
                    progress=lambda r: 5.0, total=10.0, unit="item")
    assert out == [1, 2]
    err = capsys.readouterr().err
    assert "2.0/10.0" in err and "10.0/10.0" in err


def test_dashboard_listens_on_localhost_and_wants_the_token():
    script = textwrap.dedent("""
        import json, os, urllib.error, urllib.request
        from pathlib import Path
        from cluster.runtime import RayConfig, init_ray, shutdown_ray

        info = init_ray(RayConfig(num_cpus=1, dashboard=True))
        url = "http://" + info["dashboard_url"] + "/api/version"

        def status(headers):
            try:
                return urllib.request.urlopen(urllib.request.Request(url, headers=headers),
                                              timeout=20).status
            except urllib.error.HTTPError as err:
                return err.code

        token = os.environ.get("RAY_AUTH_TOKEN") or (
            Path.home() / ".ray" / "auth_token").read_text().strip()
        print(json.dumps(dict(url=info["dashboard_url"], anonymous=status({}),
                              token=status({"Authorization": f"Bearer {token}"}))))
        shutdown_ray()
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=180, cwd=Path(__file__).parents[2])
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["url"].startswith("127.0.0.1:")
    assert out["anonymous"] == 401 and out["token"] == 200
