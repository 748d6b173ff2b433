"""Camera-image perception: the FlowAD model (ego-guided partition, spatial/temporal flow
prediction and fusion, sparse detection and motion heads), its dataset, training, open-loop
metrics and the per-frame inference wrapper.

Public entry points: `perception.inference.FlowADPerception` / `Detections`,
`perception.model.FlowADModel` / `load_checkpoint` / `save_checkpoint`, `perception.train.train`,
`perception.evaluate.evaluate_checkpoint`, `perception.config.load_config`.
"""
