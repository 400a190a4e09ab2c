"""The dashboard in a real browser (Debian's headless Chromium, driven by Playwright),
during a running job on a secure local cluster.

Alice's browser shows her certificate: the page must list her job and not Bob's, show the
layers advance without a reload (server-sent events), draw maps and plots with real
pixels, state the times, the ETA and the error figures the layer files bear out, and cancel
her job; a job compared with open loop, once done, gets a summary whose figures are its
metrics'. A browser without a certificate gets no page at all.
"""

from __future__ import annotations

import json
import os
import re
import signal
import statistics
import time
import zipfile
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import numpy as np
import playwright.sync_api as playwright
import pytest
from helpers import LocalCluster, StartCluster, job_document, layers_of, wait_until
from inkjet.runtime.client import Client
from inkjet.runtime.session import SessionSettings, close, open_session

CHROMIUM = Path("/usr/bin/chromium")
DOCS = Path(__file__).resolve().parent.parent / "docs"
LEASE_S = 2.0
"""The test cluster's Zenoh lease (tests/helpers.py local_cluster)."""
PICTURES = ("heights", "error", "pattern", "bed", "errors", "convergence")

if not CHROMIUM.is_file() and os.environ.get("CI") != "true":
    pytest.skip(
        f"no {CHROMIUM}: install Debian's chromium (apt-get install chromium; .ci/run does)",
        allow_module_level=True,
    )
pytestmark = [pytest.mark.browser, pytest.mark.cluster]


def job(name: str, layers: int, open_loop: bool = False) -> dict:
    return job_document(
        name=name, seed=3, grid={"nx": 48, "ny": 48}, part={"layers": layers},
        controller={"regions": [3, 3], "horizon": 3}, compare_open_loop=open_loop,
    )  # fmt: skip


@pytest.fixture(scope="module")
def cluster(start_cluster: StartCluster) -> Iterator[LocalCluster]:
    with start_cluster("dashbrowser", users=("alice", "bob"), dashboard=True) as running:
        yield running


def client_as(running: LocalCluster, user: str):
    settings = SessionSettings(
        connect=[running.state.endpoint],
        namespace="dashbrowser",
        certs=running.state.certs,
        user=user,
    )
    session = open_session(settings, user)
    return session, Client(session, settings.keys, timeout=30, user=user)


def as_user(origin: str, certs: Path, name: str) -> dict:
    """Browser context options showing the certificate ``name`` to the dashboard."""
    return {
        "ignore_https_errors": True,  # the cluster's CA is not one the browser trusts
        "client_certificates": [
            {
                "origin": origin,
                "certPath": str(certs / f"{name}.pem"),
                "keyPath": str(certs / f"{name}.key"),
            }
        ],
    }


PIXELS_JS = """(id) => {
  const image = document.getElementById(id);
  if (!image.complete || image.naturalWidth === 0) return null;
  const canvas = document.createElement("canvas");
  canvas.width = image.naturalWidth;
  canvas.height = image.naturalHeight;
  const context = canvas.getContext("2d");
  context.drawImage(image, 0, 0);
  const data = context.getImageData(0, 0, canvas.width, canvas.height).data;
  const colours = new Set();
  let sum = 0, squares = 0;
  for (let i = 0; i < data.length; i += 4) {
    const grey = (data[i] + data[i + 1] + data[i + 2]) / 3;
    sum += grey; squares += grey * grey;
    if (colours.size < 1000) colours.add(`${data[i]},${data[i + 1]},${data[i + 2]}`);
  }
  const n = data.length / 4, mean = sum / n;
  const std = Math.sqrt(squares / n - mean * mean);
  return {width: image.naturalWidth, colours: colours.size, std: std};
}"""


def seconds_of(text: str) -> int:
    """The page's durations ("12 s", "4 min 07 s", "1 h 02 min") in seconds."""
    units = {"h": 3600, "min": 60, "s": 1}
    return sum(int(n) * units[u] for n, u in re.findall(r"(\d+) (h|min|s)\b", text))


def rms_um(text: str, label: str = "RMS error") -> list[float]:
    """Every "``label`` 12.3 µm" figure in ``text``, in µm."""
    return [float(n) for n in re.findall(rf"{label} ([\d.]+) µm", text)]


def layer_rms_um(layer: dict[str, np.ndarray]) -> float:
    """A layer file's RMS error against its reference, in µm, computed here."""
    return 1000 * float(np.sqrt(np.mean((layer["heights"] - layer["reference"]) ** 2)))


def scale_tops(layer: dict[str, np.ndarray]) -> list[float]:
    """The tops of a layer file's height, error and drop scales, in µm and pL, computed
    here: the error's is its largest absolute value (the scale is symmetric about zero)."""
    error = np.abs(layer["heights"] - layer["reference"]).max()
    return [
        1000 * float(layer["heights"].max()),
        1000 * float(error),
        float(layer["pattern"].max()),
    ]


def map_tops(page) -> list[float]:
    """The tops of the three maps' scales as the page writes them under the pictures."""
    texts = page.evaluate(
        "['heights', 'error', 'pattern'].map((m) => "
        "document.getElementById(`${m}-scale`).textContent)"
    )
    return [scale_top(text) for text in texts]


def scale_top(text: str) -> float:
    """The top of a scale the page writes ("0 to 667 µm", "0 to 1.02 mm", "0 to 938 pL"),
    lengths in µm."""
    top, unit = re.search(r"to ([\d.]+) (µm|mm|pL)", text).groups()
    return float(top) * (1000 if unit == "mm" else 1)


def on_page(page, expression: str, what: str, limit: float = 60.0):
    """Poll ``expression`` in the page until it is truthy (from outside: the page's
    content security policy forbids the string evaluation Playwright's own wait uses)."""
    return wait_until(lambda: page.evaluate(expression), what, limit, pause=0.05)


def test_the_owner_watches_her_job_live_and_cancels_it(cluster: LocalCluster) -> None:
    alice_session, alice = client_as(cluster, "alice")
    bob_session, bob = client_as(cluster, "bob")
    certs = Path(cluster.state.certs)
    url = cluster.state.dashboard
    assert url is not None and url.startswith("https://127.0.0.1:")
    origin = url.rstrip("/")
    try:
        mine = alice.call("submit", config=job("alices", 400))[0]["job_id"]
        theirs = bob.call("submit", config=job("bobs", 3))[0]["job_id"]
        wait_until(
            lambda: alice.call("status", job_id=mine)[0]["layers_done"]["dmpc"] >= 1,
            "alice's first layer",
        )
        with playwright.sync_playwright() as driver:
            browser = driver.chromium.launch(
                executable_path=str(CHROMIUM), args=["--no-sandbox", "--disable-gpu"]
            )
            try:
                anonymous = browser.new_context(ignore_https_errors=True).new_page()
                with pytest.raises(playwright.Error):
                    anonymous.goto(url, timeout=10_000)
                worker = browser.new_context(**as_user(origin, certs, "worker"))
                refused = worker.new_page().goto(url)
                assert refused is not None and refused.status == 403, "a service is no user"
                worker.close()
                context = browser.new_context(
                    viewport={"width": 1400, "height": 1000}, **as_user(origin, certs, "alice")
                )
                page = context.new_page()
                page.goto(url)
                on_page(page, "Number(document.body.dataset.layersShown) >= 1", "a layer")
                assert page.inner_text("#who") == "signed in as alice"
                first = int(page.evaluate("document.body.dataset.layersShown"))
                on_page(  # no reload: the next layers come by events
                    page,
                    f"Number(document.body.dataset.layersShown) >= {first + 2}",
                    "two more layers on the page",
                )
                rows = page.locator("#jobs tbody tr")
                ids = [rows.nth(i).get_attribute("data-job") for i in range(rows.count())]
                assert mine in ids and theirs not in ids
                assert page.inner_text(f'tr[data-job="{mine}"] td:nth-child(2)') == "alice"
                for name in PICTURES:  # a newer layer's picture may be on its way in
                    pixels = wait_until(
                        lambda name=name: page.evaluate(PIXELS_JS, name), f"{name} drawn", 30
                    )
                    assert pixels["width"] > 0 and pixels["colours"] > 8, (name, pixels)
                    assert pixels["std"] > 5, (name, pixels)
                layers = page.inner_text(f'tr[data-job="{mine}"] td.layers')
                assert int(layers.split("dmpc ")[1].split("/")[0]) >= first + 2, layers
                assert page.inner_text("#live") == "live"
                assert page.get_attribute("#live", "class") == "live"
                fit = page.inner_text("#fit")  # the newest layer's one-step model error
                assert "model error" in fit and "% of the layer" in fit and "µm" in fit, fit

                jobs_dir = Path(cluster.state.state_dir) / "jobs"
                shown = page.evaluate(  # read at once: a refresh may come between two reads
                    "({figures: document.getElementById('figures').textContent,"
                    " picked: document.getElementById('picked').textContent,"
                    " heights: document.getElementById('heights-scale').textContent})"
                )
                number = int(re.match(r"DMPC layer (\d+):", shown["figures"]).group(1))
                assert shown["picked"].startswith(f"DMPC layer {number}/400:"), shown  # newest
                with np.load(jobs_dir / mine / "dmpc" / f"layer_{number - 1:03d}.npz") as stored:
                    on_disk = dict(stored)
                assert rms_um(shown["figures"]) == pytest.approx([layer_rms_um(on_disk)], rel=5e-3)
                assert "no open loop to compare with" in shown["figures"], shown
                top = scale_top(shown["heights"])
                assert top == pytest.approx(1000 * on_disk["heights"].max(), rel=5e-3), shown

                status = alice.call("status", job_id=mine)[0]["job"]
                elapsed = seconds_of(page.inner_text(f'tr[data-job="{mine}"] td.elapsed'))
                since = time.time() - datetime.fromisoformat(status["started"]).timestamp()
                assert abs(elapsed - since) <= 3, (elapsed, since)
                submitted = page.evaluate(  # the submit time, as the browser writes a time
                    "(iso) => new Date(Date.parse(iso)).toLocaleTimeString()", status["submitted"]
                )
                assert page.inner_text(f'tr[data-job="{mine}"] td.submitted') == submitted
                eta_cell = f'tr[data-job="{mine}"] td.eta'
                has_eta = f"document.querySelector('{eta_cell}').textContent.includes('left')"
                on_page(page, has_eta, "an ETA")
                listed = page.request.get(f"{origin}/api/jobs").json()["jobs"]
                eta = next(j for j in listed if j["id"] == mine)["eta"]
                stored_at = sorted(
                    p.stat().st_mtime for p in (jobs_dir / mine / "dmpc").glob("layer_*")
                )
                wall = statistics.median(np.diff(stored_at))  # the layers' own wall times
                assert 0.5 * wall - 0.2 <= eta["layer_seconds"] <= 2 * wall + 0.2, (eta, wall)
                cell = page.evaluate(  # what the page shows, and the ETA it holds, at once
                    f"(() => {{ const c = document.querySelector('{eta_cell}');"
                    " return {text: c.textContent, at: Number(c.dataset.eta)}; })()"
                )
                left = cell["at"] - time.time()
                assert abs(seconds_of(cell["text"].split("left")[0]) - left) <= (
                    2 if left < 3600 else 60
                ), (cell, left)
                assert abs(cell["at"] - eta["at"]) <= max(5, 0.2 * left), (cell, eta)
                page.screenshot(path=str(DOCS / "dashboard.png"), full_page=True)

                # an earlier layer picked shows its own maps, and the rest stays live
                page.select_option("#pick", label="DMPC layer 1")
                on_page(page, "document.body.dataset.mapsOf === 'dmpc/0'", "layer 1's maps")
                with np.load(jobs_dir / mine / "dmpc" / "layer_000.npz") as stored:
                    first_layer = dict(stored)
                assert map_tops(page) == pytest.approx(scale_tops(first_layer), rel=5e-3)
                assert "/layers/dmpc/0/heights.png" in page.get_attribute("#heights", "src")
                assert page.inner_text("#maps-of").startswith("maps of DMPC layer 1 (picked")
                shown_then = int(page.evaluate("document.body.dataset.layersShown"))
                on_page(
                    page,
                    f"Number(document.body.dataset.layersShown) > {shown_then} && "
                    "document.body.dataset.mapsOf === 'dmpc/0'",
                    "a new layer while layer 1 stays picked",
                )
                assert map_tops(page) == pytest.approx(scale_tops(first_layer), rel=5e-3)
                assert page.input_value("#pick") == "dmpc/0"
                missing = page.request.get(f"{origin}/api/jobs/{mine}/layers/dmpc/399")
                assert missing.status == 404 and "no dmpc layer 399" in missing.text()
                page.select_option("#pick", index=0)  # the newest again: it follows the print
                on_page(page, "document.body.dataset.mapsOf === 'newest'", "the newest maps")
                assert page.inner_text("#maps-of").startswith("maps of the newest layer, DMPC")

                more = alice.call("submit", config=job("alices-more", 2))[0]["job_id"]
                queued = alice.call("submit", config=job("alices-next", 3, open_loop=True))[0][
                    "job_id"
                ]
                row = f'tr[data-job="{queued}"]'
                on_page(page, f"document.querySelector('{row}')", "the queued job listed", 30)
                # a queued job of the running one's settings: its ETA follows the running
                # job's, from DMPC's median layer; bob's job lies between, unseen by alice
                on_page(
                    page,
                    f"document.querySelector('tr[data-job=\"{more}\"] td.eta')"
                    "?.textContent.startsWith('≥ ')",
                    "the queued job's ETA",
                    30,
                )
                listed = {j["id"]: j for j in page.request.get(f"{origin}/api/jobs").json()["jobs"]}
                ahead, waiting = listed[mine]["eta"], listed[more]["eta"]
                assert waiting["starts"] == ahead["at"] and waiting["lower_bound"], waiting
                per_layer = waiting["per_layer"]["dmpc"]
                assert waiting["at"] - waiting["starts"] == pytest.approx(2 * per_layer)
                assert 0.5 * wall - 0.2 <= per_layer <= 2 * wall + 0.2, (waiting, wall)
                assert listed[queued]["eta"] is None, "its open loop was never timed"
                page.click(f"{row} td:nth-child(1)")
                on_page(  # no layer yet: its maps are not shown, no broken images
                    page,
                    f"document.body.dataset.job === '{queued}' && "
                    "document.getElementById('heights').closest('figure').hidden && "
                    "!document.getElementById('bed').closest('figure').hidden",
                    "the queued job shown without maps",
                )
                page.click(f'tr[data-job="{mine}"] td:nth-child(1)')
                on_page(page, f"document.body.dataset.job === '{mine}'", "alice's job again")

                # a worker dies mid-job: the page raises an alert within two leases
                os.kill(cluster.state.processes["worker-1"], signal.SIGKILL)
                killed = time.monotonic()
                on_page(
                    page,
                    "document.querySelector('#alerts .alert[data-worker=\"worker-1\"]')",
                    "the lost worker alerted",
                    limit=2 * LEASE_S,
                )
                alerted = time.monotonic() - killed
                assert alerted <= 2 * LEASE_S, alerted
                assert alice.call("status", job_id=mine)[0]["job"]["status"] == "running"
                assert "worker-1 lost at" in page.inner_text("#alerts")

                forged = page.request.post(f"{origin}/api/jobs/{mine}/cancel")  # no header
                assert forged.status == 403, forged.text()
                asked: list[str] = []
                page.once("dialog", lambda dialog: (asked.append(dialog.message), dialog.dismiss()))
                page.click(f'tr[data-job="{mine}"] button.cancel')
                wait_until(lambda: asked, "the confirmation asked")
                assert mine in asked[0]
                time.sleep(1.0)  # a dismissed confirmation cancels nothing
                assert alice.call("status", job_id=mine)[0]["job"]["status"] == "running"
                page.once("dialog", lambda dialog: dialog.accept())
                page.click(f'tr[data-job="{mine}"] button.cancel')
                on_page(
                    page,
                    f"document.querySelector('tr[data-job=\"{mine}\"] td.status')"
                    "?.textContent === 'cancelled'",
                    "the job cancelled on the page",
                )
                on_page(page, "!document.getElementById('summary').hidden", "the summary")
                assert page.inner_text("#summary-title") == "Job cancelled: cancelled on request"
                assert page.inner_text("#results") == str((jobs_dir / mine).resolve())
                assert page.inner_text("#fetch") == f"inkjet result {mine} --out results/{mine}"
                ended = alice.call("status", job_id=mine)[0]["job"]
                took = datetime.fromisoformat(ended["finished"]) - datetime.fromisoformat(
                    ended["started"]
                )
                times = page.inner_text("#summary-times")
                assert seconds_of(times.split(" from start")[0]) == round(took.total_seconds())
                assert "last layer's error" in page.inner_text("#summary-errors")

                # the job compared with open loop runs next (after bob's): once done, its
                # summary states its metrics, and its earlier layers can be looked at
                wait_until(
                    lambda: alice.call("status", job_id=queued)[0]["job"]["status"] == "done",
                    "alice's job with open loop done",
                    limit=180,
                )
                page.click(f'tr[data-job="{queued}"] td:nth-child(1)')
                on_page(
                    page,
                    f"document.body.dataset.job === '{queued}' && "
                    "document.getElementById('summary-title').textContent === 'Job done'",
                    "the summary of the job with open loop",
                )
                files = alice.call("result", job_id=queued)[1]
                metrics = json.loads(files["metrics.json"].tobytes())
                final = page.inner_text("#summary-errors")
                assert final.startswith("final error against the reference, DMPC layer 3:"), final
                dmpc, ol = metrics["dmpc"], metrics["ol"]
                assert rms_um(final) == pytest.approx([1000 * dmpc["rms_error_mm"]], rel=5e-3)
                assert rms_um(final, "open loop at this layer: RMS") == pytest.approx(
                    [1000 * ol["rms_error_mm"]], rel=5e-3
                ), final
                better = round(100 * dmpc["improvement_over_ol"])
                worded = f"{better} % lower" if better >= 0 else f"{-better} % higher"
                assert f"DMPC's RMS {worded} than open loop" in final, (final, better)
                assert "ol 3/3 · dmpc 3/3" in page.inner_text("#summary-times")
                assert page.inner_text(f'tr[data-job="{queued}"] td.eta').startswith("done ")

                # its results from the page: the final profile shown, files and a zip
                profile = wait_until(
                    lambda: page.evaluate(PIXELS_JS, "profile"), "the final profile", 30
                )
                assert profile["colours"] > 8 and profile["std"] > 5, profile
                with page.expect_download() as fetched:
                    page.click("#downloads a:text('metrics.json')")
                assert Path(fetched.value.path()).read_bytes() == files["metrics.json"].tobytes()
                with page.expect_download() as fetched:
                    page.click("#downloads a.zip")
                assert fetched.value.suggested_filename == f"{queued}.zip"
                with zipfile.ZipFile(fetched.value.path()) as archive:
                    zipped = {name: archive.read(name) for name in archive.namelist()}
                assert zipped == {f"{queued}/{p}": c.tobytes() for p, c in files.items()}
                assert f"all {len(files)} files as a zip" in page.inner_text("#downloads a.zip")

                page.select_option("#pick", label="open loop layer 2")
                picked = page.inner_text("#picked")
                assert picked.startswith("open loop layer 2/3: RMS error"), picked
                assert rms_um(picked) == pytest.approx(
                    [layer_rms_um(layers_of(files, "ol")[1])], rel=5e-3
                ), picked
                on_page(page, "document.body.dataset.mapsOf === 'ol/1'", "open loop's maps")
                assert map_tops(page) == pytest.approx(
                    scale_tops(layers_of(files, "ol")[1]), rel=5e-3
                )
                page.select_option("#pick", label="DMPC layer 1")
                picked = page.inner_text("#picked")
                first = [layer_rms_um(layers_of(files, c)[0]) for c in ("dmpc", "ol")]
                assert rms_um(picked) == pytest.approx(first[:1], rel=5e-3), picked
                assert rms_um(picked, "open loop at this layer: RMS") == pytest.approx(
                    first[1:], rel=5e-3
                ), picked
            finally:
                browser.close()
        assert alice.call("status", job_id=mine)[0]["job"]["status"] == "cancelled"
        assert bob.call("status", job_id=theirs)[0]["job"]["status"] != "cancelled"
    finally:
        close(alice_session, "alice")
        close(bob_session, "bob")


def test_the_screenshot_is_in_the_docs() -> None:
    assert (DOCS / "dashboard.png").is_file()
    assert "dashboard.png" in (DOCS / "dashboard.md").read_text()
