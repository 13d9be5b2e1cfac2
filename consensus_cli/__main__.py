"""`python -m consensus_cli ...` runs the `consensus` CLI; so does `torchrun ... -m consensus_cli train-expert ...`."""

from consensus_cli.cli.app import app

if __name__ == "__main__":
    app(prog_name="consensus")
