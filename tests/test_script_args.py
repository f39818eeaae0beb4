"""The scripts refuse bad arguments with a usage error (exit status 2) before any work, and a
gain sweep refuses chunk files that hold other combinations than its own."""

import importlib.util
import pathlib

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _script(name):
    spec = importlib.util.spec_from_file_location(f"{name}_args_under_test",
                                                  ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


BAD = {
    "gain_sweep": [
        ["--kp-range", "-10", "1000"],  # log-spaced: gave NaN gains
        ["--kv-range", "60", "1"],  # LO > HI
        ["--kvj-range", "0", "50"],
        ["--duration", "0"],
        ["--noise", "-0.1"],
        ["--amplitude", "nan"],
    ],
    "tune_gains": [
        ["--chunk", "0"],  # used to fail only in the grid phase, after the tuning
        ["--lr", "-1"],
        ["--duration", "-2"],
        ["--effort", "-1"],
        ["--sweep", "/nonexistent/sweep"],
    ],
    "train_rl": [
        ["--learning-rate", "-1"],
        ["--discounting", "5"],
        ["--hidden", "0", "-3"],
        ["--entropy-cost", "-1"],
    ],
    "visualize": [["--bench-steps", "0"]],
}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_arguments_are_usage_errors(name, tmp_path, capsys):
    mod = _script(name)
    parse = mod.parse_args if hasattr(mod, "parse_args") else mod.main
    for argv in BAD[name]:
        with pytest.raises(SystemExit) as e:
            parse(argv)
        assert e.value.code == 2, argv
        assert "error:" in capsys.readouterr().err, argv
    if name != "visualize":  # --out naming a file, not a folder
        f = tmp_path / "a_file"
        f.write_text("")
        with pytest.raises(SystemExit) as e:
            mod.parse_args(["--out", str(f)])
        assert e.value.code == 2
    if hasattr(mod, "parse_args"):
        mod.parse_args(["--out", str(tmp_path / "out")])  # the defaults parse


@pytest.mark.timeout(120)
def test_gain_sweep_refuses_chunks_of_another_sweep(tmp_path, capsys):
    """Chunks count as done when their file exists; without the config file (deleted, or the
    chunks copied in) a sweep used to reuse another sweep's rows as its own."""
    gs = _script("gain_sweep")
    a = gs.parse_args(["--quick", "--out", str(tmp_path)])
    gains = gs.combinations(a)[: a.chunk]
    frames = ("left_ee", "right_ee")
    cols = gs.columns(frames)

    def chunk_file(g, idx0=0):
        rows = [[idx0 + i, *(float(v) for v in gi), *([0.0] * (len(cols) - 4))]
                for i, gi in enumerate(g)]
        (tmp_path / "chunk_00000.csv").write_text(gs.rows_csv(cols, rows))
        return tmp_path / "chunk_00000.csv"

    assert gs.chunk_matches(chunk_file(gains), 0, gains)
    assert not gs.chunk_matches(chunk_file(gains * (1 + 1e-12)), 0, gains)
    assert not gs.chunk_matches(chunk_file(gains, idx0=4), 0, gains)
    assert not gs.chunk_matches(chunk_file(gains[:-1]), 0, gains)
    chunk_file(np.flip(gains, axis=0))
    assert gs.main(["--quick", "--out", str(tmp_path)]) == 2
    assert "holds other combinations" in capsys.readouterr().err


@pytest.mark.timeout(120)
def test_native_choice_of_the_batched_scripts():
    """--native (gain_sweep.py, tune_gains.py): off never, on only on a CPU (else an error),
    auto on a CPU for the formulations with a warm active set where the kernels build."""
    from hqp_jax import native

    assert native.wanted("off", "rhqp", "cpu") is False
    assert native.wanted("on", "rhqp", "cpu") is True
    assert native.wanted("auto", "rhqp", "gpu") is False
    assert native.wanted("auto", "osf", "cpu") is False
    assert native.wanted("auto", "hqp", "cpu") is native.available()
    with pytest.raises(ValueError, match="needs the CPU"):
        native.wanted("on", "rhqp", "gpu")
    with pytest.raises(ValueError, match="choice must be"):
        native.wanted("yes", "rhqp", "cpu")
    for name in ("gain_sweep", "tune_gains"):
        assert _script(name).parse_args(["--native", "off"]).native == "off"
