"""`UlflocTrainer`: the event writers get nerfstudio's per-step scalars at logging steps only, and the
model computes its training metrics at those steps only."""

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def test_per_step_scalars_are_written_at_logging_steps(synthetic_root, tmp_path):
    from ulfloc_ns.dataparsers.posed_colmap import PosedColmapDataParserConfig
    from ulfloc_ns.trainer import UlflocTrainer
    from ulfloc_ns.training import make_config, setup_trainer

    cfg = make_config(PosedColmapDataParserConfig(data=synthetic_root), tmp_path, max_steps=7, device="cpu")
    cfg.logging.steps_per_log = 3
    trainer = setup_trainer(cfg)
    assert isinstance(trainer, UlflocTrainer)
    model, psnr_steps = trainer.pipeline.model, []
    inner = model.get_metrics_dict

    def get_metrics_dict(outputs, batch):
        metrics = inner(outputs, batch)
        if "psnr" in metrics:
            psnr_steps.append(model.step)
        return metrics

    model.get_metrics_dict = get_metrics_dict
    trainer.train()
    assert psnr_steps == [0, 3, 6]
    events = EventAccumulator(str(next(cfg.get_base_dir().rglob("events.out.tfevents*")))).Reload()
    steps = {tag: [e.step for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}
    # nerfstudio writes these at every step (the rays per second from step 2, the final total at the end).
    for tag in ("Train Iter (time)", "ETA (time)", "learning_rate/means", "Train Loss",
                "Train Metrics Dict/psnr", "Train Metrics Dict/gaussian_count"):
        assert steps[tag] == [0, 3, 6], (tag, steps[tag])
    assert steps["Train Rays / Sec"] == [3, 6]
    assert steps["Train Total (time)"] == [7]
    assert all(e.value > 5 for e in events.Scalars("Train Metrics Dict/psnr"))
