from liplab.cli import ORDER, build_parser


def test_help_lists_commands(cli):
    code, out, _ = cli("--help")
    assert code == 0
    assert "bench" in out and "centimetres" in out


def test_unknown_command_fails(cli):
    code, _, err = cli("no-such-stage")
    assert code == 2
    assert "invalid choice" in err


def test_every_command_has_help(cli):
    parser = build_parser()
    names = [a for a in parser._subparsers._group_actions[0].choices]
    assert names, "no subcommands registered"
    for name in names:
        code, out, _ = cli(name, "--help")
        assert code == 0 and "usage: liplab " + name in out
    known = [n for n in names if n in ORDER]
    assert known == sorted(known, key=ORDER.index)


def test_evaluate_help_lists_every_shipped_protocol(cli):
    from liplab.resources import protocol_names

    code, out, _ = cli("evaluate", "--help")
    assert code == 0 and "shipped protocols:" in out
    listed = [line.split()[0] for line in out.split("shipped protocols:")[1].strip().splitlines()]
    assert listed == protocol_names() and "learning_curve" in listed
