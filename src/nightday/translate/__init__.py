"""ToDayGAN night-to-day translation: generator, checkpoints, inference and training.

Example:
    >>> import numpy as np
    >>> from nightday.translate import ComboGenerator, GeneratorConfig, Translator
    >>> translator = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2)), device="cpu")
    >>> translator.translate(np.zeros((32, 48, 3), np.uint8)).shape
    (32, 48, 3)
"""

from nightday.discriminators import load_original_discriminator  # loads a discriminator; kept here too (0.1.0)
from nightday.translate._checkpoint import (
    convert_original,
    infer_generator_config,
    load_generator,
    load_original_generator,
    save_generator,
)
from nightday.translate._data import UnpairedImages, augment, denoised_copies, scan_images
from nightday.translate._generator import (
    DAY,
    GENERATOR_PRESETS,
    NIGHT,
    ComboGenerator,
    GeneratorConfig,
    ResnetBlock,
    ResnetDecoder,
    ResnetEncoder,
)
from nightday.translate._inference import Translator, resolve_device, to_image, to_tensor
from nightday.translate._losses import RetrievalTargets, softmax_retrieval_loss, triplet_retrieval_loss
from nightday.translate._pretrained import PRETRAINED, PretrainedTranslator
from nightday.translate._synthetic import NightCamera
from nightday.translate._train import TRAIN_PRESETS, ImagePool, TrainConfig, Trainer

__all__ = [
    "ComboGenerator",
    "DAY",
    "GENERATOR_PRESETS",
    "GeneratorConfig",
    "ImagePool",
    "NIGHT",
    "NightCamera",
    "PRETRAINED",
    "PretrainedTranslator",
    "ResnetBlock",
    "ResnetDecoder",
    "ResnetEncoder",
    "RetrievalTargets",
    "TRAIN_PRESETS",
    "TrainConfig",
    "Trainer",
    "Translator",
    "UnpairedImages",
    "augment",
    "convert_original",
    "denoised_copies",
    "infer_generator_config",
    "load_generator",
    "load_original_discriminator",
    "load_original_generator",
    "resolve_device",
    "save_generator",
    "scan_images",
    "softmax_retrieval_loss",
    "to_image",
    "to_tensor",
    "triplet_retrieval_loss",
]
