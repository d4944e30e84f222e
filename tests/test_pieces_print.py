"""Printing a design in pieces: beds in turn on one printer, at once on two, one failing."""

import io
import json

from fourdmesh.cli import main
from fourdmesh.cli._farm import prompt_clear
from fourdmesh.printer.farm import Farm, load_beds


def _bed_lines(k: int, n: int) -> list[str]:
    # Distinct moves per bed (X and F tell the bed apart) so that the printer's log shows which ran.
    lines = ["G28", "G90", "G1 Z0.4 F600"]
    lines += [f"G1 X{20 + k * 50 + (i % 40):.1f} Y{10 + i * 0.5:.1f} F{3000 + k}" for i in range(n)]
    return lines


def make_outdir(tmp_path, beds: int, n: int = 60):
    out = tmp_path / "design"
    index = {"format": 1, "pieces": [], "beds": [], "joins": []}
    for k in range(1, beds + 1):
        folder = out / f"piece-{k}"
        folder.mkdir(parents=True)
        (folder / "pattern.gcode").write_text("; piece %d\n" % k + "\n".join(_bed_lines(k, n)) + "\n")
        index["pieces"].append({"name": f"piece-{k}", "folder": f"piece-{k}", "bed": k})
        index["beds"].append({"name": f"bed-{k}", "gcode": f"piece-{k}/pattern.gcode", "pieces": [f"piece-{k}"]})
    (out / "pieces.json").write_text(json.dumps(index))
    return out


def moves_run(printer) -> list[str]:
    """The G1 moves a simulated printer executed, in order (its --log)."""
    return [e["cmd"] for e in printer.log() if e["cmd"].startswith("G1 X")]


def bed_moves(k: int, n: int = 60) -> list[str]:
    return [line for line in _bed_lines(k, n) if line.startswith("G1 X")]


def test_beds_in_turn_with_yes(fake_printer_factory, tmp_path, capsys):
    printer = fake_printer_factory()
    out = make_outdir(tmp_path, 3)
    assert main(["print", str(out), "--port", printer.port, "--yes"]) == 0
    assert moves_run(printer) == bed_moves(1) + bed_moves(2) + bed_moves(3)  # every line once, in order
    assert "3 of 3 beds printed" in capsys.readouterr().out


def test_two_printers_at_once(fake_printer_factory, tmp_path, capsys):
    a, b = fake_printer_factory(), fake_printer_factory()
    out = make_outdir(tmp_path, 4)
    assert main(["print", str(out), "--port", a.port, "--port", b.port, "--yes"]) == 0
    runs = [moves_run(a), moves_run(b)]
    seen = []
    for run in runs:
        assert run, "both printers print"
        # Each printer's log is whole beds, one after another, each line once and in order.
        k_list = []
        i = 0
        while i < len(run):
            k = int(run[i].rsplit("F", 1)[1]) - 3000
            assert run[i:i + 60] == bed_moves(k)
            k_list.append(k)
            i += 60
        assert k_list == sorted(k_list)  # a printer takes the queue's next bed
        seen += k_list
    assert sorted(seen) == [1, 2, 3, 4]
    assert "4 of 4 beds printed" in capsys.readouterr().out


def test_one_printer_failing_leaves_the_other_printing(fake_printer_factory, tmp_path, capsys):
    bad = fake_printer_factory(disconnect_at_line=25)
    good = fake_printer_factory()
    out = make_outdir(tmp_path, 3)
    farm = Farm(load_beds(out), [bad.port, good.port])
    rows = farm.run()
    failed, ok = rows
    assert failed.failed and not failed.done and failed.state == "stopped"
    k_failed = int(failed.failed.split("-")[1])
    rest = [k for k in (1, 2, 3) if k != k_failed]
    assert ok.done == [f"bed-{k}" for k in rest] and not ok.failed
    assert moves_run(good) == sum((bed_moves(k) for k in rest), [])
    assert 0 < len(moves_run(bad)) < 60
    # Through the CLI the same run exits non-zero and names the failed bed, in one line.
    bad2, good2 = fake_printer_factory(disconnect_at_line=25), fake_printer_factory()
    assert main(["print", str(out), "--port", bad2.port, "--port", good2.port, "--yes"]) != 0
    captured = capsys.readouterr()
    last = captured.err.strip().splitlines()[-1]
    assert "2 of 3 beds printed" in last and f"on {bad2.port}" in last
    assert "Traceback" not in captured.err


def test_the_bed_is_cleared_between_beds(fake_printer_factory, tmp_path):
    printer = fake_printer_factory()
    out = make_outdir(tmp_path, 3, n=20)
    asked = io.StringIO()
    farm = Farm(load_beds(out), [printer.port], ask_clear=prompt_clear(io.StringIO("\nq\n"), asked))
    rows = farm.run()
    assert rows[0].done == ["bed-1", "bed-2"]  # Enter before bed-2, q before bed-3
    assert asked.getvalue().count("Clear the bed") == 2 and "bed-3" in asked.getvalue()
    assert farm.remaining == ["bed-3"]
    assert moves_run(printer) == bed_moves(1, 20) + bed_moves(2, 20)


def test_a_one_piece_outdir_prints_its_pattern(fake_printer_factory, tmp_path, capsys):
    printer = fake_printer_factory()
    (tmp_path / "pattern.gcode").write_text("\n".join(_bed_lines(7, 30)) + "\n")
    assert main(["print", str(tmp_path), "--port", printer.port, "--yes"]) == 0
    assert moves_run(printer) == bed_moves(7, 30)


def test_a_folder_that_is_not_a_design_in_pieces(tmp_path, capsys):
    assert main(["print", str(tmp_path), "--port", "fake", "--yes"]) == 2
    err = capsys.readouterr().err
    assert "pieces.json" in err and len(err.strip().splitlines()) == 1


def test_a_missing_bed_is_refused_before_printing(tmp_path, capsys):
    out = make_outdir(tmp_path, 2)
    (out / "piece-2" / "pattern.gcode").unlink()
    assert main(["print", str(out), "--port", "fake", "--yes"]) == 2
    assert "bed-2" in capsys.readouterr().err


def test_farm_screen_one_row_per_printer(fake_printer_factory, tmp_path):
    import asyncio
    import time

    from fourdmesh.tui.farm_app import ClearQuestions, FarmApp

    a, b = fake_printer_factory(), fake_printer_factory()
    out = make_outdir(tmp_path, 3, n=20)
    questions = ClearQuestions()
    farm = Farm(load_beds(out), [a.port, b.port], ask_clear=questions)
    app = FarmApp(farm, questions)

    async def scenario():
        async with app.run_test(size=(140, 20)) as pilot:
            deadline = time.monotonic() + 60
            # The printer that finishes first waits for its bed to be cleared: its row says so.
            while not questions.waiting and time.monotonic() < deadline:
                await pilot.pause(0.05)
            i = next(iter(questions.waiting))
            table = app.query_one("DataTable")
            # The rows are redrawn on a timer, which a loaded machine runs late: wait for it.
            while "CLEAR BED" not in str(table.get_row_at(i)[1]) and time.monotonic() < deadline:
                await pilot.pause(0.05)
            assert table.row_count == 2
            assert "CLEAR BED" in str(table.get_row_at(i)[1])
            table.move_cursor(row=i)
            await pilot.press("enter")
            while farm.running and time.monotonic() < deadline:
                await pilot.pause(0.05)
                if questions.waiting:  # the other printer finished too: stop it there
                    j = next(iter(questions.waiting))
                    table.move_cursor(row=j)
                    await pilot.press("s")
            await pilot.pause(0.3)
            shown = sorted(bed for k in range(2) for bed in str(table.get_row_at(k)[6]).split(", ") if bed != "-")
            assert shown == ["bed-1", "bed-2", "bed-3"]  # the rows show what each printer printed
            await pilot.press("q")

    asyncio.run(scenario())
    assert sorted(bed for r in farm.rows for bed in r.done) == ["bed-1", "bed-2", "bed-3"]
    runs = moves_run(a) + moves_run(b)
    assert sorted(runs) == sorted(bed_moves(1, 20) + bed_moves(2, 20) + bed_moves(3, 20))


def test_ctrl_c_cancels_every_printer(fake_printer_factory, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    a, b = fake_printer_factory(time_scale=1.0), fake_printer_factory(time_scale=1.0)  # slow: real-time moves
    out = make_outdir(tmp_path, 2, n=400)
    proc = subprocess.Popen([sys.executable, "-m", "fourdmesh", "print", str(out), "--port", a.port, "--port", b.port,
                             "--yes"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (moves_run(a) and moves_run(b)):
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=90)
    assert proc.returncode == 130, err
    assert "cancelled: 0 of 2 beds" in err
    for printer in (a, b):
        assert 0 < len(moves_run(printer)) < 400  # stopped part way, on both printers
