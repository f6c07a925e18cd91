"""Training (sec. V-A; docs/training.md): ``config`` (strict TrainConfig, losses by name), ``loop``
(Trainer: Adam, step budget, validation, atomic resumable checkpoints, DDP under torchrun),
``validation`` (M-Score, distillation loss), ``state`` (trainer state in safetensors), ``runtime``
(device, bf16, per-step seeds), ``logs`` (CSV, TensorBoard), ``commands`` (``astrofeat train``)."""
