"""The Ray runtime: an embedded token-authenticated cluster, a dashboard on localhost only."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cluster.runtime import RayConfig, init_ray, shutdown_ray


@pytest.fixture(scope="module")
def ray_cluster():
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


def test_embedded_cluster_is_new_even_where_another_is_recorded():
    """``ray.init()`` without an address joins the cluster last recorded in /tmp/ray (what a
    ``ray start`` or a test cluster leaves); an embedded one must not."""
    script = textwrap.dedent("""
        import json
        from ray.cluster_utils import Cluster
        from cluster.runtime import RayConfig, init_ray, shutdown_ray

        other = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
        try:
            info = init_ray(RayConfig(num_cpus=2))
            print(json.dumps(dict(cpus=info["resources"]["CPU"], embedded=info["embedded"])))
            shutdown_ray()
        finally:
            other.shutdown()
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=180, cwd=Path(__file__).parents[2])
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"cpus": 2.0, "embedded": True}
