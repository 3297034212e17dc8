"""The `aoctl` command line: dataset generation, reconstruction, and every error path."""

import json
import subprocess
import sys

import numpy as np
import pytest

from aoctl.cli.main import main
from calibration.dataset import load_npz

SMALL = ["--pupil-pixels", "128", "--size", "64", "--pixel-scale", "0.5"]
MODEL = ["--pupil-pixels", "64"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "set.npz"
    assert main(["dataset", "generate", "--modes", "10", "--count", "2", "--seed", "3", *SMALL, str(out)]) == 0
    return out


def run(args, capsys):
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def write_npz(path, **arrays):
    base = {"images": np.ones((3, 32, 32)), "diversity": np.array([-0.5, 0.0, 0.5]), "pixel_scale": 0.5}
    base.update(arrays)
    np.savez(path, **{k: v for k, v in base.items() if v is not None})
    return str(path)


def test_generate_and_reconstruct_json(dataset, capsys):
    d = load_npz(dataset)
    assert d.images.shape == (2, 3, 64, 64) and d.coefficients.shape == (2, 10)
    code, out, _ = run(["reconstruct", str(dataset), "--modes", "10", *MODEL, "--json"], capsys)
    assert code == 0
    doc = json.loads(out)
    assert doc["convention"] == "noll" and doc["units"] == "waves"
    assert len(doc["results"]) == 2
    for r, truth in zip(doc["results"], d.coefficients, strict=True):
        assert len(r["coefficients"]) == 10 and r["coefficients"][:3] == [0.0, 0.0, 0.0]
        assert r["seconds"] > 0
        # what the command printed is the truth it was given back: the wavefront found, its RMS and its error
        truth_rms = float(np.sqrt(np.sum(truth[3:] ** 2)))
        assert r["residual_rms"] < 0.05 * truth_rms and r["efficiency"] > 0.95
        assert r["rms"] == pytest.approx(truth_rms, abs=r["residual_rms"] + 1e-6)
        assert np.abs(np.asarray(r["coefficients"]) - truth).max() < 0.05 * truth_rms


def test_without_method_or_modes_the_config_chooses_the_hybrid(tmp_path, capsys):
    """[reconstruction] modes 25 and method auto: the hybrid (the shipped unet25), at its accuracy on
    paper-protocol samples."""
    d = tmp_path / "set25.npz"
    assert (
        main(["dataset", "generate", "--modes", "25", "--count", "2", "--seed", "5", "--pupil-pixels", "256", str(d)])
        == 0
    )
    code, out, _ = run(["reconstruct", str(d), "--json"], capsys)
    report = json.loads(out)
    assert code == 0 and report["method"] == "hybrid" and report["modes"] == 25
    assert all(r["efficiency"] > 0.99 for r in report["results"]), report["results"]


def test_readable_table(dataset, capsys):
    code, out, _ = run(
        [
            "reconstruct",
            str(dataset),
            "--modes",
            "10",
            *MODEL,
            "--method",
            "lbfgs",
            "--starts",
            "2",
            "--init",
            "random",
        ],
        capsys,
    )
    lines = out.strip().splitlines()
    assert code == 0 and "method lbfgs" in lines[0] and "residual" in lines[1]
    assert len([ln for ln in lines[2:4] if ln.split()[0] in ("0", "1")]) == 2  # one row per sample
    rows = {int(ln.split()[0]): ln for ln in lines[5:]}  # the coefficient table: j, name, one column per sample
    assert sorted(rows) == list(range(2, 11)) and "defocus" in rows[4] and "vertical coma" in rows[7]
    assert len(rows[4].split()) == 1 + 1 + 2  # j, "defocus", sample 0, sample 1


def test_reconstruct_writes_the_wavefront_map_and_refuses_a_bad_path(dataset, tmp_path, capsys):
    png = tmp_path / "map.png"
    code, _, err = run(["reconstruct", str(dataset), "--modes", "10", *MODEL, "--map", str(png)], capsys)
    assert code == 0 and png.stat().st_size > 5000 and str(png) in err
    code, _, err = run(["reconstruct", str(dataset), "--modes", "10", *MODEL, "--map", str(tmp_path / "m.jpg")], capsys)
    assert code == 2 and "ending in .png" in err
    code, _, err = run(["reconstruct", str(dataset), "--modes", "10", "--threads", "0"], capsys)
    assert code == 2 and "--threads" in err


def test_image_files_png16_and_tiff(tmp_path, capsys):
    import cv2
    import tifffile

    d = load_npz(_intensity_set(tmp_path))
    frames = d.images[0]
    paths = []
    for k, f in enumerate(frames):
        p = tmp_path / (f"plane{k}.png" if k != 1 else f"plane{k}.tif")
        cv2.imwrite(str(p), f.astype(np.uint16)) if p.suffix == ".png" else tifffile.imwrite(p, f.astype(np.uint16))
        paths.append(str(p))
    code, out, err = run(
        [
            "reconstruct",
            *paths,
            "--diversity",
            "-0.5",
            "0",
            "0.5",
            "--pixel-scale",
            "0.5",
            "--modes",
            "10",
            *MODEL,
            "--json",
        ],
        capsys,
    )
    assert code == 0, err
    found = np.asarray(json.loads(out)["results"][0]["coefficients"])
    assert np.sqrt(np.sum((found - d.coefficients[0])[3:] ** 2)) < 0.05


def _intensity_set(tmp_path):
    out = tmp_path / "cam.npz"
    assert (
        main(
            [
                "dataset",
                "generate",
                "--modes",
                "10",
                "--count",
                "1",
                "--seed",
                "9",
                *SMALL,
                "--photons",
                "1e7",
                "--bits",
                "16",
                str(out),
            ]
        )
        == 0
    )
    return out


@pytest.mark.parametrize(
    "arrays,match",
    [
        ({"images": np.ones((32, 32))}, "shape"),
        ({"images": np.full((3, 32, 32), np.nan)}, "NaN"),
        ({"diversity": np.array([0.0, 0.5])}, "2 diversity values for 3 planes"),
        ({"pixel_scale": None}, "missing key"),
        ({"images": np.ones((0, 3, 32, 32))}, "empty"),
        ({"images": np.zeros((3, 32, 32))}, "flat"),
        ({"images": np.array(["a"] * 3)}, "numeric"),
        ({"pixel_scale": np.array([0.5, 0.5])}, "scalar"),
    ],
)
def test_bad_npz_gives_one_line_and_exit_2(tmp_path, capsys, arrays, match):
    path = write_npz(tmp_path / "bad.npz", **arrays)
    code, out, err = run(["reconstruct", path, "--modes", "10"], capsys)
    assert code == 2 and out == ""
    assert match in err and err.count("\n") == 1 and "Traceback" not in err


def test_saturated_pixels_are_masked_and_said_or_refused_by_ncc(tmp_path, capsys):
    img = np.zeros((3, 32, 32), dtype=np.uint8)
    img[:, 14:18, 14:18] = 255
    img[:, 10, 10] = 3
    path = write_npz(tmp_path / "sat.npz", images=img)
    code, out, err = run(["reconstruct", path, "--modes", "10", "--json"], capsys)
    assert code == 0 and "16 saturated pixels" in err and "masked" in err
    assert all("16 saturated pixels" in w for w in json.loads(out)["results"][0]["warnings"][:3])
    code, _, err = run(["reconstruct", path, "--modes", "10", "--objective", "ncc"], capsys)
    assert code == 2 and "saturated" in err


@pytest.mark.parametrize(
    "content, says",
    [
        (b"", "not a phase-diversity .npz (empty"),
        (b"not a zip file at all", "not a phase-diversity .npz (not a zip archive"),
        (b"\x80\x04\x95pickled", "not a phase-diversity .npz (not a zip archive"),  # numpy would talk of pickles
        (b"\x93NUMPY\x01\x00", "a single .npy array, not a phase-diversity .npz"),
        (b"PK\x03\x04garbage", "not a readable .npz archive"),
    ],
)
def test_unreadable_files(tmp_path, capsys, content, says):
    p = tmp_path / "broken.npz"
    p.write_bytes(content)
    code, _, err = run(["reconstruct", str(p), "--modes", "10"], capsys)
    assert code == 2 and says in err and "pickle" not in err and len(err.strip().splitlines()) == 1
    png = tmp_path / "broken.png"
    png.write_bytes(content)
    code, _, err = run(
        [
            "reconstruct",
            str(png),
            str(png),
            str(png),
            "--diversity",
            "-0.5",
            "0",
            "0.5",
            "--pixel-scale",
            "0.25",
            "--modes",
            "10",
        ],
        capsys,
    )
    assert code == 2 and "unreadable image" in err


def test_usage_errors(tmp_path, dataset, capsys):
    code, _, err = run(["reconstruct", str(tmp_path / "missing.npz"), "--modes", "10"], capsys)
    assert code == 2 and "no such file" in err
    code, _, err = run(["reconstruct", str(dataset), "--modes", "2"], capsys)
    assert code == 2 and "--modes" in err
    code, _, err = run(["reconstruct", "a.png", "b.png", "--modes", "10"], capsys)
    assert code == 2 and "--diversity" in err
    code, _, err = run(["reconstruct", str(dataset), "--modes", "10", "--diversity", "0"], capsys)
    assert code == 2 and "an .npz carries its own" in err
    code, _, err = run(["reconstruct", str(dataset), "--modes", "10", "--device", "cuda:7"], capsys)
    assert code == 2 and "cuda" in err


def test_network_methods_refuse_a_request_no_model_serves(dataset, tmp_path, capsys):
    for method in ("nn", "hybrid"):
        code, out, err = run(["reconstruct", str(dataset), "--modes", "10", "--method", method], capsys)
        assert code == 2 and out == "" and "no shipped network for 10 modes" in err
    code, _, err = run(["reconstruct", str(dataset), "--modes", "10", "--method", "nn", "--model", "unet25"], capsys)
    assert code == 2 and "trained for 25 modes" in err and len(err.strip().splitlines()) == 1
    code, _, err = run(
        ["reconstruct", str(dataset), "--modes", "10", "--method", "nn", "--model", str(tmp_path / "x.pt")], capsys
    )
    assert code == 2 and "no such model file" in err


def test_bad_config_file(tmp_path, dataset, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[reconstruction]\nmodez = 3\n")
    code, _, err = run(["--config", str(cfg), "reconstruct", str(dataset), "--modes", "10"], capsys)
    assert code == 2 and "modez" in err
    cfg.write_text("not toml [")
    code, _, err = run(["--config", str(cfg), "reconstruct", str(dataset), "--modes", "10"], capsys)
    assert code == 2 and "TOML" in err


def test_a_calibration_of_more_modes_than_the_reference_holds_is_refused_before_any_device(capsys):
    code, out, err = run(["calibrate", "--modes", "100", "--iterations", "1"], capsys)
    assert code == 2 and "more than the loop's reference holds (45" in err
    assert "opening the devices" not in out + err


def test_shipped_config_is_the_default():
    from pathlib import Path

    from aoctl.config import Config, load_config

    assert load_config(Path(__file__).parents[1] / "config.toml") == Config()


@pytest.mark.slow  # a fresh interpreter per command: the README's command stays under 3 min
def test_console_script_end_to_end(tmp_path):
    """The installed entry point: real process, real exit code, no traceback on bad input."""
    bad = write_npz(tmp_path / "bad.npz", images=np.full((3, 32, 32), np.inf))
    proc = subprocess.run(
        [sys.executable, "-m", "aoctl", "reconstruct", bad, "--modes", "10"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "NaN or inf" in proc.stderr and "Traceback" not in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "aoctl", "demo", "--modes", "10", "--json"], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["results"][0]["residual_rms"] < 1e-3


def test_dataset_generate_errors_and_augmented_sets(tmp_path, capsys):
    base = ["dataset", "generate", "--modes", "10", "--count", "2", "--seed", "1", *SMALL]
    code, _, err = run([*base, str(tmp_path / "out.txt")], capsys)
    assert code == 2 and ".npz" in err
    code, _, err = run([*base, "--augment", "0.5", "--photons", "1e5", str(tmp_path / "a.npz")], capsys)
    assert code == 2 and "--augment" in err
    code, _, err = run([*base, "--augment", "1.5", str(tmp_path / "a.npz")], capsys)
    assert code == 2 and "augment_strength" in err
    code, _, err = run([*base, "--bits", "0", str(tmp_path / "a.npz")], capsys)
    assert code == 2 and "bit_depth" in err
    assert not (tmp_path / "a.npz").exists()  # nothing half-written on refusal
    out = tmp_path / "aug.npz"
    assert run([*base, "--augment", "1.0", str(out)], capsys)[0] == 0
    d = load_npz(out)
    assert d.kind == "amplitude" and d.metadata["augment_strength"] == 1.0
    assert np.allclose(d.images.max(axis=(-2, -1)), 1.0)


def test_client_verbs_import_nothing_heavy():
    import subprocess
    import sys

    heavy = "('torch', 'cv2', 'matplotlib', 'numpy', 'drivers', 'sim')"
    code = (
        "import sys; from aoctl.cli.main import main; "
        "main(['status', '--timeout', '0.05', '--command-endpoint', 'ipc:///nonexistent/aoctl']); "
        f"print(sorted(m for m in {heavy} if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
    assert "cannot reach the daemon at ipc:///nonexistent/aoctl" in r.stderr and "aoctl serve" in r.stderr


def test_ci_runs_the_readme_test_command_and_then_the_slow_tests():
    from pathlib import Path

    root = Path(__file__).parents[1]
    readme = (root / "README.md").read_text()
    lines = [ln.strip() for ln in (root / ".ci" / "run").read_text().splitlines()]
    at = next(i for i, ln in enumerate(lines) if ln.startswith("python3 -m venv"))
    command = lines[at]
    assert f"    {command}\n" in readme and command.endswith('python -m pytest -m "not slow"')
    assert [ln for ln in lines[at + 1 :] if ln] == ["lint-imports", "python -m pytest -m slow -rP"]
    setup = "\n".join(lines[:at])  # before it: the OS packages of the browser test, and its switches
    assert "apt-get install" in setup and "AOCTL_REQUIRE_BROWSER=1" in setup


@pytest.mark.parametrize(
    "flags, match",
    [
        (["--read-noise", "3"], "needs --gain"),
        (["--gain", "0"], "--gain must be > 0"),
        (["--gain", "2", "--read-noise", "-1"], "--read-noise >= 0"),
        (["--saturation", "-5"], "--saturation must be > 0"),
    ],
)
def test_bad_camera_flags_give_one_line_and_exit_2(tmp_path, capsys, flags, match):
    img = np.zeros((3, 32, 32))
    img[:, 14:18, 14:18] = 100.0
    path = write_npz(tmp_path / "f.npz", images=img)
    code, out, err = run(["reconstruct", path, "--modes", "10", *flags], capsys)
    assert code == 2 and out == "" and match in err and err.count("\n") == 1


def test_camera_keys_of_the_file_are_read_and_checked(tmp_path, capsys):
    img = np.zeros((3, 32, 32))
    img[:, 14:18, 14:18] = 100.0
    ok = write_npz(tmp_path / "ok.npz", images=img, gain=np.float64(2.0), read_noise=np.float64(3.0))
    assert load_npz(ok).gain == 2.0 and load_npz(ok).read_noise == 3.0
    half = write_npz(tmp_path / "half.npz", images=img, gain=np.float64(2.0))
    code, _, err = run(["reconstruct", half, "--modes", "10"], capsys)
    assert code == 2 and "gain and read_noise come together" in err


def test_the_settings_reference_is_generated_from_the_models_and_config_toml_shows_what_a_lab_sets():
    import tomllib
    from pathlib import Path

    from aoctl import settings_reference

    root = Path(__file__).parents[1]
    shipped = tomllib.loads((root / "config.toml").read_text())
    committed = (root / "docs" / "settings.md").read_text()
    assert committed == settings_reference.render(shipped), (
        "run: python -m aoctl.settings_reference config.toml docs/settings.md"
    )
    shown = settings_reference._shown(shipped)
    assert 40 <= len(shown) <= 65, len(shown)  # about 60: what a lab sets, not every knob
    assert not any(key.startswith("sim") for key in shown)  # the simulator's settings are not a lab's
