"""Linearization against the thesis's printed (5.14) and (5.22), the friction refit, the CLI."""

import numpy as np
import pytest

from server.cli import main
from sim import Params, linearize
from sim.linearize import state_labels
from sim.params import TUNED_B1, TUNED_B2

#: (5.14): balancing, x = (theta, theta_dot, d, d_dot) about 0
A_5_14 = np.array(
    [
        [0, 1, 0, 0],
        [11.881, -0.484, -360.429, -3.720],
        [0, 0, 0, 1],
        [-7.073, -0.166, 2.060, -16.847],
    ]
)
B_5_14 = np.array([0, 1123.9, 0, -6.423])
#: (5.22): revolving, x = (theta, theta_dot, alpha, alpha_dot) about (pi/2, 0, 0, 0)
A_5_22 = np.array(
    [
        [0, 1, 0, 0],
        [3.916, 0.023, -25.945, 0.788],
        [0, 0, 0, 1],
        [295.617, -4.812, 406.644, -11.085],
    ]
)
B_5_22 = np.array([0, 1092.3, 0, -4061.2])
PRINTED = {"balancing": (A_5_14, B_5_14), "revolving": (A_5_22, B_5_22)}
DAMPING = [(1, 1), (1, 3), (3, 1), (3, 3)]  # entries of A that hold b1, b2


@pytest.mark.parametrize("mode", ["balancing", "revolving"])
def test_thesis_model_reproduces_the_printed_matrices(mode: str) -> None:
    A_ref, B_ref = PRINTED[mode]
    A, B = linearize(mode, Params.thesis(), model="thesis")
    assert A.shape == (4, 4) and B.shape == (4, 1)
    ours = np.concatenate([A.ravel(), B.ravel()])
    ref = np.concatenate([A_ref.ravel(), B_ref])
    big = np.abs(ref) > 0.1
    assert big.sum() == {"balancing": 12, "revolving": 11}[mode]
    rel = np.abs(ours[big] - ref[big]) / np.abs(ref[big])
    assert rel.max() < 0.02
    assert rel.max() < 0.0035  # what it is (0.31 %): the print rounds, e.g. I2 = 1.308e-6
    # the small entries (0.023 in (5.22)) are still right to their printed digits
    assert np.abs(ours[~big] - ref[~big]).max() < 0.002


def test_refit_of_the_tuned_frictions_from_the_printed_damping_entries() -> None:
    """The damping entries are linear in (b1, b2): least squares over both prints.

    Each entry's residual is taken relative to the printed value (the entries span
    0.02 to 17); an unweighted fit moves b1 by -0.3 % and b2 by 0.02 %.
    """
    rows, rhs = [], []
    for mode, (A_ref, _) in PRINTED.items():
        A0 = linearize(mode, Params.thesis().replace(b1=0.0, b2=0.0), model="thesis")[0]
        A1 = linearize(mode, Params.thesis().replace(b1=1.0, b2=0.0), model="thesis")[0] - A0
        A2 = linearize(mode, Params.thesis().replace(b1=0.0, b2=1.0), model="thesis")[0] - A0
        for i, j in DAMPING:
            w = 1.0 / abs(A_ref[i, j])
            rows.append([w * A1[i, j], w * A2[i, j]])
            rhs.append(w * (A_ref[i, j] - A0[i, j]))
    (b1, b2), *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
    assert b1 == pytest.approx(TUNED_B1, rel=1e-3)
    assert b2 == pytest.approx(TUNED_B2, rel=1e-3)
    # the identified values of chapter 4 do not reproduce the print
    A_id = linearize("balancing", Params.identified(), model="thesis")[0]
    assert abs(A_id[1, 1] - A_5_14[1, 1]) / abs(A_5_14[1, 1]) > 0.5


def test_exact_model_differs_where_the_thesis_energies_are_wrong() -> None:
    A_t = linearize("balancing", model="thesis")[0]
    A_e, B_e = linearize("balancing", model="exact")
    # ball on the centreline: only the gravity stiffness m2 g R and the mass matrix differ
    assert A_e[1, 0] == pytest.approx(1.78, abs=0.01)  # thesis 11.9: the 4 I2 spin term
    assert B_e[3, 0] == pytest.approx(25.15, abs=0.05)  # thesis -6.42: rolling-coupling sign
    assert A_e[3, 2] == pytest.approx(-8.07, abs=0.01)  # thesis +2.06
    assert A_e[1, 2] == pytest.approx(A_t[1, 2], rel=2e-3)  # -m2 g / I: both right
    with pytest.raises(ValueError, match="mode"):
        linearize("hovering")
    with pytest.raises(ValueError, match="model"):
        linearize("balancing", model="approximate")


def _parse(out: str) -> tuple[list[str], list[str], np.ndarray, list[complex]]:
    lines = out.splitlines()
    header = lines[1].split()
    labels, rows = [], []
    for line in lines[2:6]:
        label, *values = line.split()
        labels.append(label)
        rows.append([float(v) for v in values])
    assert lines[6].startswith("eigenvalues")
    eig = []
    for line in lines[7:11]:
        re_, im = line.split()[:2]
        eig.append(complex(float(re_), float(im.rstrip("j"))))
    return header, labels, np.array(rows), eig


@pytest.mark.parametrize("mode", ["balancing", "revolving"])
@pytest.mark.parametrize("model", ["thesis", "exact"])
def test_cli_prints_labelled_matrices_and_eigenvalues(capsys, mode: str, model: str) -> None:
    assert main(["linearize", "--mode", mode, "--model", model]) == 0
    header, labels, table, eig = _parse(capsys.readouterr().out)
    names = state_labels(mode)
    assert header[:4] == list(names) and header[4:] == ["B", "(tau)"]
    assert labels == [n + "'" for n in names]
    A, B = linearize(mode, model=model)
    np.testing.assert_allclose(table[:, :4], A, atol=1e-4)
    np.testing.assert_allclose(table[:, 4], B[:, 0], atol=1e-4)
    ref = np.linalg.eigvals(A)
    for ev in ref:
        assert min(abs(ev - e) for e in eig) < 2e-4
    assert any(e.real > 0 for e in eig)  # both equilibria are open-loop unstable


def test_cli_reads_a_params_file_and_rejects_a_bad_one(tmp_path, capsys) -> None:
    path = tmp_path / "p.toml"
    Params.thesis().replace(m2=0.05).to_toml(path)
    assert main(["linearize", "--params", str(path), "--model", "thesis"]) == 0
    _, _, table, _ = _parse(capsys.readouterr().out)
    A = linearize("balancing", Params.thesis().replace(m2=0.05), model="thesis")[0]
    np.testing.assert_allclose(table[:, :4], A, atol=1e-4)
    path.write_text("m2 = -1\n")
    assert main(["linearize", "--params", str(path)]) == 2
    assert "Params.m2" in capsys.readouterr().err
