"""The run log's files: ``curve.png`` is drawn when due and at close."""

from dadac_jax.runfiles import run_log


def eval_row(step: int) -> dict:
    return {"kind": "eval", "step": step, "return_mean": -float(step), "returns": [-float(step)]}


def test_the_curve_is_drawn_when_due_and_at_close_never_lost(tmp_path):
    lazy = run_log.RunLog(tmp_path / "lazy", {"x": 1}, plot_every_s=3600)
    for step in (0, 100, 200):
        lazy.log(eval_row(step))
    assert not (tmp_path / "lazy" / "curve.png").exists()  # not due yet
    lazy.close()
    assert (tmp_path / "lazy" / "curve.png").stat().st_size > 0  # the evaluations since: drawn

    eager = run_log.RunLog(tmp_path / "eager", {"x": 1}, plot_every_s=0)
    eager.log(eval_row(0))
    curve = tmp_path / "eager" / "curve.png"
    first = curve.read_bytes()
    eager.log({"kind": "train", "step": 50})
    assert curve.read_bytes() == first  # a train row draws nothing
    eager.log(eval_row(100))
    assert curve.read_bytes() != first  # due at every evaluation
    curve.unlink()
    eager.close()
    assert not curve.exists()  # nothing new since the last drawing

    stopped = run_log.RunLog(tmp_path / "stopped", {"x": 1}, plot_every_s=3600)
    stopped.log(eval_row(0))
    stopped.close(quiet=True)  # a run stopped by an error still gets its curve
    assert (tmp_path / "stopped" / "curve.png").exists()
