"""The documentation site: builds with --strict (a broken reference fails), and its pages render in a browser."""

import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _required(tool: str):
    """In CI (CI=true) a missing tool is a failure, elsewhere a skip."""
    if os.environ.get("CI") == "true":
        pytest.fail(f"{tool} is required in CI (.ci/run installs it)")
    pytest.skip(f"{tool} not installed")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    if importlib.util.find_spec("mkdocs") is None:
        _required("mkdocs")
    out = tmp_path_factory.mktemp("site")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    run = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
                         cwd=ROOT, capture_output=True, text=True, env=env, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    return out


def _dom(page: Path) -> str:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        _required("chromium")
    with tempfile.TemporaryDirectory() as profile:
        run = subprocess.run([browser, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--dump-dom",
                              page.as_uri()], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout


def test_api_page_lists_inverse_dynamics(site):
    dom = _dom(site / "api" / "index.html")
    assert "inverse_dynamics" in dom and "batch_inverse_dynamics" in dom
    module_page = _dom(site / "api" / "ttrs_jax.dynamics" / "index.html")
    assert 'id="ttrs_jax.dynamics.inverse_dynamics"' in module_page


def test_home_page_is_the_readme_with_working_figures(site):
    dom = _dom(site / "index.html")
    assert "Two commands" in dom
    for image in (site / "figures").glob("*.png"):
        assert image.stat().st_size > 0
    assert 'src="figures/paper_helix_forces.png"' in dom
    assert (site / "figures" / "paper_helix_forces.png").is_file()
