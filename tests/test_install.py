"""A plain (non-editable) install, started from another folder, serves the landing page and finds its models.

The package is built from a copy of the repository's packaging inputs (so the build leaves nothing
in the work tree) and installed with pip, without its dependencies and without the network, into a
fresh venv that sees the test environment's package folders through a ``.pth`` file. Its lines add
folders to ``sys.path`` but do not run those folders' own ``.pth`` files, so the test environment's
editable install of this project (an import hook run from such a file) stays out: ``import app``
finds only the installed copy.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from serving import HANG_S, serve_command, stop_server

from app.bench.server import free_port

REPO = Path(__file__).resolve().parent.parent
#: What a build of the package reads.
PACKAGING_INPUTS = ("pyproject.toml", "setup.py", "README.md", "app", "static", "models")
START_TIMEOUT_S = HANG_S  # a ceiling for a hang: a first start compiles the law
pytestmark = pytest.mark.slow  # a fresh venv and a pip install


def run(cmd: list[str], **kwargs: object) -> subprocess.CompletedProcess[str]:
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False, **kwargs)  # type: ignore[call-overload]
    assert out.returncode == 0, f"{' '.join(cmd)} failed:\n{out.stdout}\n{out.stderr}"
    return out  # type: ignore[no-any-return]


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The python of a fresh venv holding a plain install of the package."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc")
    for name in PACKAGING_INPUTS:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        else:
            shutil.copy2(path, src / name)
    venv = tmp / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / "bin" / "python"
    target = Path(run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    # the test environment's package folders, with those its .pth files add (pin's cmeel prefix), but
    # neither the checkout (PYTHONPATH, a static editable install) nor the editable install's import hook
    folders = [p for p in sys.path if p and Path(p).is_dir() and not is_checkout_source(Path(p))]
    (target / "test-environment.pth").write_text("\n".join(folders) + "\n")
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index"]
    run([*pip, "--target", str(target), str(src)])
    return python


def is_checkout_source(folder: Path) -> bool:
    """Whether ``folder`` is the checkout's own source rather than a package folder of the environment.

    A venv may live inside the checkout (CI makes ``.ci-venv`` there): its site-packages holds the
    dependencies and must stay on the path, while the checkout itself must not.
    """
    folder = folder.resolve()
    environment = {Path(sys.prefix).resolve(), Path(sys.base_prefix).resolve()}
    if any(folder.is_relative_to(prefix) for prefix in environment):
        return False
    return folder.is_relative_to(REPO.resolve())


def clean_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "BIMANUAL_CMP_DATA")}


def test_the_install_is_a_copy_not_the_checkout(installed: Path, tmp_path: Path) -> None:
    code = "import app, app.resources as r; print(app.__file__, r.resource_dir('static'), r.resource_dir('models'))"
    lines = run([str(installed), "-c", code], cwd=tmp_path, env=clean_env()).stdout.split()
    site_packages = installed.parent.parent
    assert all(Path(p).is_relative_to(site_packages) for p in lines), lines
    assert (Path(lines[1]) / "index.html").is_file() and (Path(lines[1]) / "vendor" / "uplot").is_dir()
    assert (Path(lines[2]) / "scene.xml").is_file()


def test_a_plain_install_serves_the_landing_page_from_any_folder(
    installed: Path, data_copy: Path, tmp_path: Path
) -> None:
    """On a copy of the session's learned data: the installed copy loads that CMP only if its own robot
    model has the same hash (CMP.load checks it), so a loaded CMP proves the models were found. It does not
    wait for the loop: the installed copy's numba cache is empty, and its cold compile is app.warmup's
    test (test_warmup), not this one's."""
    port, viser_port = free_port(), free_port()
    cmd = [str(installed), *serve_command(port, viser_port, data_copy)[1:]]
    log = tmp_path / "serve.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=out, stderr=out, env=clean_env())
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5.0) as client:
            deadline = time.monotonic() + START_TIMEOUT_S
            while True:
                assert proc.poll() is None, f"the server exited:\n{log.read_text()}"
                assert time.monotonic() < deadline, f"no landing page:\n{log.read_text()}"
                try:
                    page = client.get("/")
                    break
                except httpx.TransportError:
                    time.sleep(0.2)
            assert page.status_code == 200 and "<html" in page.text and "/static/app.js" in page.text
            for asset in ("/static/app.js", "/static/style.css", "/static/vendor/uplot/uPlot.iife.min.js"):
                assert client.get(asset).status_code == 200, asset
            # the robot model is found too: the stored CMP is loaded against it (learning_progress 1)
            while True:
                health = client.get("/api/health").json()
                assert health["status"] != "error", health["error"]
                if health["status"] == "running" or health["learning_progress"] == 1.0:
                    break
                assert time.monotonic() < deadline, f"the session did not start:\n{log.read_text()}"
                time.sleep(0.2)
            assert "no stored CMP" not in log.read_text(), "the stored CMP was not taken (learned again)"
    finally:
        stop_server(proc)


def test_a_checkout_uses_the_repository_folders() -> None:
    from app.resources import DATA_FOLDERS, resource_dir

    for name in DATA_FOLDERS:
        assert resource_dir(name) == REPO / name
    with pytest.raises(ValueError, match="not one of the package's data folders"):
        resource_dir("data")
