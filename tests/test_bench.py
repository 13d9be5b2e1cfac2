"""consensus bench: the training-throughput timing runs the real training step and refuses bad options."""

import pytest

from consensus_cli.errors import ConsensusError
from consensus_cli.experiments.bench import time_training


def test_training_throughput_times_a_real_step():
    res = time_training(("tactile",), size="tiny", batch_size=2, steps=1)
    t = res["tactile"]
    assert t["samples_per_s"] > 0 and t["median_s_per_step"] > 0
    assert (t["size"], t["K"], t["batch_size"]) == ("tiny", 2, 2)


@pytest.mark.parametrize("kw, word", [({"modalities": ("sonar",)}, "sonar"), ({"steps": 0}, "--train-steps")])
def test_training_throughput_rejects_bad_options(kw, word):
    with pytest.raises(ConsensusError, match=word):
        time_training(**{"modalities": ("tactile",), "size": "tiny", "batch_size": 2, "steps": 1, **kw})
