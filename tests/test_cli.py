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



def _leaf_parsers(parser, path=()):
    """(subcommand path, parser) of every command that takes options."""
    import argparse

    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield path, parser
    for action in subs:
        for name, sub in action.choices.items():
            yield from _leaf_parsers(sub, (*path, name))


def test_a_seeded_corpus_of_bad_option_values_is_refused_in_one_line_naming_the_option(capsys):
    import numpy as np

    from jmandril import cli

    rng = np.random.default_rng(0)
    junk = ["x", "", "1,x", "nan", "inf", "1.5", "-1", "0x10", str(2**31), str(10**20),
            "１", "1e3"]
    tried = 0
    for path, parser in _leaf_parsers(cli.build_parser()):
        argv = list(path)  # every positional and required option given a placeholder
        for a in parser._actions:
            if not a.option_strings and a.dest != "help":
                argv.append("x")
            elif a.required:
                argv += [a.option_strings[0], list(a.choices)[0] if a.choices else "x"]
        for a in parser._actions:
            if not a.option_strings or (a.type is None and a.choices is None):
                continue  # a free string (a path, a name): checked by the command itself
            for bad in [*rng.choice(junk, 6, replace=False),
                        "".join(rng.choice(list("0123456789,-.e x"), 5))]:
                try:
                    value = cli.build_parser().parse_args([*argv, a.option_strings[-1], bad])
                except SystemExit as err:
                    tried += 1
                    msg = capsys.readouterr().err
                    assert err.code == 2 and msg.count("\n") == 1, (path, bad, msg)
                    assert a.option_strings[-1] in msg or a.dest in msg, (path, bad, msg)
                    continue
                # Accepted: only a value the option's own type or choices call valid.
                got = getattr(value, a.dest)
                assert a.choices is None or got in a.choices, (path, a.dest, bad)
                assert bad.isascii(), (path, a.dest, bad)  # no other script's digits
                assert not isinstance(got, int) or abs(got) <= cli.INT32_MAX, (path, bad)
    assert tried > 200
