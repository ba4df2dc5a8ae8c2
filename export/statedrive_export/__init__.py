"""statedrive_export: the training side of statedrive.

The paper's model in PyTorch (`model`, sized by `config.ModelConfig`), the
image preprocessing shared by every reader (`preprocess`), the model bundle
the vehicle runtime loads (`bundle`), the onnxruntime oracle (`oracle`),
checkpoints (`checkpoint`), the CARLA100 episode format and a generator of
synthetic drives (`episode`, `synth`), and the `statedrive-export` CLI (`cli`).
"""

__version__ = "0.1.0"
