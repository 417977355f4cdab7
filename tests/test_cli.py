"""The command line's checks: output paths, bad values, defaults shown."""






def test_output_paths_are_checked_before_any_work(tmp_path, capsys):
    from jmandril import cli

    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    before = sorted(tmp_path.rglob("*"))
    cases = {
        ("train", "--method", "mandril", "--data", "nowhere", "--out", str(a_file)):
            f"--out {a_file} is a file; give a directory.",
        ("show", "sprites", "--out", str(tmp_path)):
            f"--out {tmp_path} is a directory; give a file's path",
        ("show", "sprites", "--out", str(a_file / "x.png")):
            f"lies under {a_file}, which is a file.",
        ("evaluate", "run", "--data", "nowhere", "--out", str(a_file / "deep" / "eval")):
            f"lies under {a_file}, which is a file.",
        ("table", str(tmp_path), "--page", str(tmp_path)): "--page",
    }
    for argv, message in cases.items():
        assert cli.main(list(argv)) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and err.count("\n") == 1, err
    assert sorted(tmp_path.rglob("*")) == before  # nothing written


def test_bad_command_line_values_get_one_line_and_exit_status_2(data_dir, tmp_path):
    import subprocess
    import sys

    # In a subprocess: argparse's own refusals exit the interpreter.
    d = str(data_dir)
    png = str(tmp_path / "x.png")
    cases = {
        ("show", "spriteworld", d, "--out", png, "--tasks", "0"): "--tasks: must be an int >= 1",
        ("show", "spriteworld", d, "--out", png, "--tasks", "999"): "--tasks must lie in [1, 4]",
        ("show", "spriteworld", d, "--out", png, "--tasks", "x"): "got 'x'",
        ("data", "spriteworld", "--out", str(tmp_path / "d"), "--seed", "-1"):
            "--seed: must be an int >= 0",
        ("data", "spriteworld", "--out", str(tmp_path / "d"), "--demos", "0"):
            "--demos: must be an int >= 1",
        ("bench", "meta-step", "--tasks", "0"): "--tasks: must be an int >= 1",
        ("bench", "meta-step", "--widths", "64,64,32"):
            "--widths: takes four comma-separated ints >= 1, got '64,64,32'",
        ("bench", "planner", "--chunk", "0"): "--chunk: must be an int >= 1",
        ("bench", "floor", "--size", "8"): "--size: must be an int >= 64",
        ("bench", "floor", "--config", "houses_cpu"): "bench floor times SpriteWorld's pieces",
        ("train", "--method", "mandril"): "required: --out",
        ("train", "--method", "bc", "--out", str(tmp_path / "r")): "invalid choice",
        ("evaluate", "r", "--data", d, "--demos", "1,x", "--out", str(tmp_path / "e")):
            "--demos takes comma-separated counts",
        ("nonsense",): "invalid choice",
    }
    for argv, message in cases.items():
        proc = subprocess.run([sys.executable, "-m", "jmandril.cli", *argv],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, (argv, proc.stderr)
        assert message in proc.stderr and proc.stderr.count("\n") == 1, (argv, proc.stderr)
        assert "Traceback" not in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written


def test_every_option_with_a_default_shows_it_zero_included():
    import argparse
    import subprocess
    import sys

    from jmandril import cli

    proc = subprocess.run([sys.executable, "-m", "jmandril.cli", "data", "spriteworld",
                           "--help"], capture_output=True, text=True, timeout=60)
    text = " ".join(proc.stdout.split())
    assert "the data set's seed (default: 0)" in text
    assert "meta-train tasks (default: 1000)" in text
    proc = subprocess.run([sys.executable, "-m", "jmandril.cli", "train", "--help"],
                          capture_output=True, text=True, timeout=60)
    assert "TensorBoard logs in OUT/tb (`tensorboard --logdir OUT/tb`" in " ".join(
        proc.stdout.split())
    fmt = cli._HELP("x")
    zero = argparse.Action(["--n"], "n", default=0, help="a count")
    assert fmt._get_help_string(zero) == "a count (default: 0)"
    flag = argparse.Action(["--f"], "f", default=False, help="a flag")
    assert fmt._get_help_string(flag) == "a flag"

