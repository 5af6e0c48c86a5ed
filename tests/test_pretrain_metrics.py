"""metrics.jsonl writing, truncation on resume, and the plots (from a run folder and for a preset's schedule)."""

from __future__ import annotations

import json

from PIL import Image

from flower_train.metrics import MetricsWriter, main, read_metrics, truncate_metrics


def _record(step: int) -> dict:
    return {
        "step": step,
        "loss": 1.0 / step,
        "loss_dataset": {"a": 1.1 / step, "b": 0.9 / step},
        "lr_flow": 1e-4 * step,
        "lr_vlm": 1e-6 * step,
    }


def test_write_read_truncate(tmp_path) -> None:
    w = MetricsWriter(tmp_path)
    for s in range(1, 6):
        w.write(_record(s))
    w.close()
    MetricsWriter(tmp_path, enabled=False).write(_record(99))  # other ranks write nothing
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 6, "lo')  # a torn line from a killed run
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2, 3, 4, 5]
    truncate_metrics(tmp_path, 3)
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [1, 2, 3]
    assert json.loads(lines[1]) == _record(2)


def test_plot_commands(tmp_path, capsys) -> None:
    w = MetricsWriter(tmp_path)
    for s in range(1, 21):
        w.write(_record(s))
    w.close()
    main(["plot", str(tmp_path)])
    png = tmp_path / "plots" / "training.png"
    assert capsys.readouterr().out.strip() == str(png)
    with Image.open(png) as im:
        assert im.format == "PNG" and im.width > 400 and im.height > 300
    out = tmp_path / "schedule.png"
    main(["schedule", "--preset", "flower", "--out", str(out)])
    with Image.open(out) as im:
        assert im.format == "PNG"
