"""The weight average (``--ema``): the checkpoint holds the average of the updates, the train
state the optimizer's own weights, a resumed run continues bit for bit, and a resume that
disagrees about which set the checkpoint holds is refused."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cueflow_rt.policy import load_base, tiny_base_config
from cueflow_rt.policy.loop import LoopConfig
from cueflow_rt.policy.synthetic import SyntheticFlowDataset
from cueflow_rt.policy.train import BaseTrainConfig, train_base, train_base_main
from cueflow_rt.policy.weight_average import (
    ONLINE_WEIGHTS,
    WeightAverage,
    WeightAverageError,
)

torch.set_num_threads(1)


def test_average_follows_the_closed_form_and_ramps_up() -> None:
    param = torch.nn.Parameter(torch.zeros(3))
    average = WeightAverage([param], decay=0.9)
    assert average.rate(0) == pytest.approx(0.1) and average.rate(1000) == 0.9
    expected = torch.zeros(3)
    for n in range(1, 40):
        with torch.no_grad():
            param.fill_(float(n))
        average.update(n)
        keep = min(0.9, (1 + n) / (10 + n))
        expected = keep * expected + (1 - keep) * float(n)
    assert torch.allclose(average.shadow[0], expected)
    assert average.shadow[0][0] < 39.0 - 3  # on a ramp it lags the last update
    with average.applied():
        assert torch.equal(param.detach(), average.shadow[0])
    assert torch.equal(param.detach(), torch.full((3,), 39.0))  # its own weights back


@pytest.mark.parametrize("decay", [-0.1, 1.0, 1.5])
def test_decay_out_of_range_is_refused(decay: float) -> None:
    with pytest.raises(WeightAverageError, match="decay"):
        WeightAverage([torch.nn.Parameter(torch.zeros(1))], decay)


def _run(ds: SyntheticFlowDataset, out: Path, ema: float, **kw: object) -> torch.nn.Module:
    loop = LoopConfig(steps=6, batch_size=4, lr=3e-3, warmup_steps=1, save_every=100, ema_decay=ema)
    train = BaseTrainConfig(loop=loop)
    return train_base(ds, tiny_base_config(), train, out, **kw)  # type: ignore[arg-type]


def test_checkpoint_holds_the_average_and_resumes_exactly(tmp_path: Path) -> None:
    ds = SyntheticFlowDataset(tiny_base_config(), episodes=4, frames_per_episode=2)
    plain = _run(ds, tmp_path / "plain", 0.0).state_dict()
    averaged = _run(ds, tmp_path / "straight", 0.99)
    saved = load_base(tmp_path / "straight").state_dict()
    assert all(torch.equal(v, saved[k]) for k, v in averaged.state_dict().items())
    online = torch.load(tmp_path / "straight" / "train_state.pt", weights_only=True)
    names = [k for k, _ in averaged.named_parameters()]
    # The optimizer's own weights are the plain run's (the average does not feed back) ...
    assert all(torch.equal(w, plain[k]) for k, w in zip(names, online[ONLINE_WEIGHTS], strict=True))
    # ... and the checkpoint's differ from them.
    assert not all(torch.equal(saved[k], plain[k]) for k in names)

    _run(ds, tmp_path / "resumed", 0.99, stop_after=3)
    resumed = _run(ds, tmp_path / "resumed", 0.99).state_dict()
    assert all(torch.equal(v, resumed[k]) for k, v in averaged.state_dict().items())


def test_resume_with_another_averaging_choice_is_refused(tmp_path: Path) -> None:
    ds = SyntheticFlowDataset(tiny_base_config(), episodes=4, frames_per_episode=2)
    _run(ds, tmp_path / "run", 0.99, stop_after=2)
    with pytest.raises(WeightAverageError, match="same --ema"):
        _run(ds, tmp_path / "run", 0.0)


def test_command_line_refuses_a_bad_decay(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    argv = ["--dataset", "synthetic:3", "--tiny", "--steps", "2", "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as exit_info:
        train_base_main([*argv, "--ema", "1.2"])
    assert exit_info.value.code == 2 and "decay in [0, 1)" in capsys.readouterr().err
    assert train_base_main([*argv, "--batch-size", "4", "--warmup-steps", "1", "--ema", "0.9"]) == 0
    assert train_base_main([*argv, "--batch-size", "4", "--warmup-steps", "1", "--steps", "3"]) == 2
    assert "same --ema" in capsys.readouterr().err
