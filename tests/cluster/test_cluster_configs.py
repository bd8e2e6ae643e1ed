"""The cluster configurations of ``cluster/configs``: the ``ray up`` YAML passes Ray's own
validation (what ``ray up`` runs before launching anything), the KubeRay ``RayJob`` has what the
operator needs, its entrypoint is ``fwm pipeline --preset cluster`` as fwm itself resolves it
(one worker per GPU of the worker group, outputs on the shared claim), both heads have the GPU
the driver's own steps use, the image installs every package of the project, and every Ray in
them is the Ray installed here (a job's client and the cluster must run the same Ray)."""

from __future__ import annotations

import copy
import json
import re
import shlex
import tomllib
from pathlib import Path

import pytest
import ray
import yaml

ROOT = Path(__file__).parents[2]
CONFIGS = ROOT / "cluster" / "configs"
IMAGE = f"rayproject/ray:{ray.__version__}-py311-gpu"
"""The base image: this Ray, Python 3.11, CUDA."""


def _load(name: str) -> dict:
    return yaml.safe_load((CONFIGS / name).read_text())


def _ray_up_checked(config: dict) -> dict:
    """``config`` filled in and validated exactly as ``ray up`` does it (no cloud calls)."""
    from ray.autoscaler._private.util import prepare_config, validate_config

    prepared = prepare_config(copy.deepcopy(config))
    validate_config(prepared)
    return prepared


def test_ray_up_yaml_passes_rays_validation_with_fixed_gpu_nodes():
    config = _ray_up_checked(_load("aws-gpu.yaml"))
    types = config["available_node_types"]
    head = types[config["head_node_type"]]
    assert head["resources"] == {"CPU": 0, "GPU": 0}  # drivers only: workers go to GPU nodes
    gpu = [t for name, t in types.items() if name != config["head_node_type"]]
    assert len(gpu) == 1 and gpu[0]["resources"]["GPU"] >= 1
    # a GPU for the driver's own steps (validation, fwm pipeline's evaluate)
    assert head["node_config"]["InstanceType"] == gpu[0]["node_config"]["InstanceType"]
    assert gpu[0]["min_workers"] == gpu[0]["max_workers"] == config["max_workers"] >= 1
    assert config["docker"]["image"] == IMAGE


def test_ray_up_yaml_installs_the_working_tree_and_starts_ray_with_token_auth():
    config = _load("aws-gpu.yaml")
    assert config["file_mounts"]["~/fwm"] == "."
    assert "~/.ray/auth_token" in config["file_mounts"]
    assert any("pip install -e ~/fwm" in c for c in config["setup_commands"])
    head, worker = config["head_start_ray_commands"], config["worker_start_ray_commands"]
    assert any("RAY_AUTH_MODE=token ray start --head" in c for c in head)
    assert any("--dashboard-host=127.0.0.1" in c for c in head)
    assert any("RAY_AUTH_MODE=token ray start --address=$RAY_HEAD_IP:6379" in c for c in worker)


@pytest.mark.parametrize("breakage", ["resources", "head_node_type"])
def test_rays_validation_rejects_a_broken_ray_up_yaml(breakage):
    from jsonschema import ValidationError

    config = _load("aws-gpu.yaml")
    if breakage == "resources":
        del config["available_node_types"]["gpu"]["resources"]
    else:
        config["head_node_type"] = "missing"
    with pytest.raises((ValidationError, ValueError)):
        _ray_up_checked(config)


def test_kuberay_rayjob_has_a_gpu_worker_group_token_auth_and_this_ray():
    job = _load("kuberay-rayjob.yaml")
    assert (job["apiVersion"], job["kind"]) == ("ray.io/v1", "RayJob")
    assert job["metadata"]["name"] and job["spec"]["shutdownAfterJobFinishes"] is True
    cluster = job["spec"]["rayClusterSpec"]
    assert cluster["rayVersion"] == ray.__version__
    assert cluster["authOptions"] == {"mode": "token"}
    head = cluster["headGroupSpec"]
    assert head["rayStartParams"] == {"num-cpus": "0", "num-gpus": "0"}
    groups = cluster["workerGroupSpecs"]
    assert len(groups) == 1
    group = groups[0]
    assert group["groupName"] and group["replicas"] == group["minReplicas"] == group["maxReplicas"]
    (worker,) = group["template"]["spec"]["containers"]
    assert int(worker["resources"]["limits"]["nvidia.com/gpu"]) >= 1
    assert worker["resources"]["limits"] == worker["resources"]["requests"]
    (head_container,) = head["template"]["spec"]["containers"]
    assert head_container["image"] == worker["image"]  # one image: the Dockerfile's
    assert head_container["resources"] == worker["resources"]  # the driver's GPU, as above
    for pod in (head["template"]["spec"], group["template"]["spec"]):
        (volume,) = pod["volumes"]
        assert volume["persistentVolumeClaim"]["claimName"] == "fwm-runs"
        (mount,) = pod["containers"][0]["volumeMounts"]
        assert (mount["name"], mount["mountPath"]) == (volume["name"], "/mnt/fwm")


def _flatten(steps: dict) -> dict:
    """Step configs by name, a step made of several configs (``delta``: its search and the
    plan it runs) as one entry per part (``delta.search``, ``delta.plan``)."""
    flat = {}
    for name, step in steps.items():
        if "out" in step:
            flat[name] = step
        else:
            flat.update({f"{name}.{part}": sub for part, sub in step.items()})
    return flat


def test_kuberay_entrypoint_is_the_cluster_preset_on_its_gpus_and_the_shared_volume(capsys):
    """The entrypoint as fwm resolves it (``--print-config``, which writes nothing): every
    step that fans out runs one worker per GPU of the worker group on the cluster the job runs
    in, and every output is on the claim."""
    from fwm.cli import main

    spec = _load("kuberay-rayjob.yaml")["spec"]
    argv = shlex.split(spec["entrypoint"])
    assert argv[:4] == ["fwm", "pipeline", "--preset", "cluster"]
    assert main([*argv[1:], "--print-config"]) == 0
    steps = _flatten(json.loads(capsys.readouterr().out)["steps"])
    (group,) = spec["rayClusterSpec"]["workerGroupSpecs"]
    (worker,) = group["template"]["spec"]["containers"]
    gpus = group["replicas"] * int(worker["resources"]["limits"]["nvidia.com/gpu"])
    fan_out = [name for name, step in steps.items() if "workers" in step]
    assert {"collect", "train", "plan", "delta.plan"} <= set(fan_out)
    for name in fan_out:
        step = steps[name]
        assert (step["address"], step["device"], step["workers"]) == ("auto", "cuda", gpus), name
    assert steps["evaluate"]["device"] == "cuda"  # in the driver: the head's GPU
    for step in steps.values():
        assert step["out"] is None or step["out"].startswith("/mnt/fwm/"), step["out"]


def test_dockerfile_builds_on_this_ray_and_copies_every_package():
    text = (CONFIGS / "Dockerfile").read_text()
    assert re.search(r"^FROM (\S+)$", text, re.M).group(1) == IMAGE
    copied = set(re.findall(r"^COPY --chown=ray:users (\w+) \1$", text, re.M))
    found = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = {p.rstrip("*") for p in found["packages"]["find"]["include"]}
    assert copied == packages
    assert 'pip install --no-cache-dir "torch==2.13.0"' in text
