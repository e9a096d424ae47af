"""DI² components, one file each; every one is (or is wrapped as) a TensorDictModule with declared keys."""

from di2_trl.modules import contracts
from di2_trl.modules.codebook import CodebookModule, DepthAwareCodebook, codebook_module
from di2_trl.modules.config import (
    CodebookConfig,
    DCMConfig,
    FusionConfig,
    HeadConfig,
    ModelConfig,
    PerceiverConfig,
    PreprocessConfig,
    TextConfig,
    ViTConfig,
    release_config,
    tiny_config,
)
from di2_trl.modules.dcm import DCM, MLPCompletion, dcm_module
from di2_trl.modules.depth_preprocess import (
    DepthPreprocess,
    RGBNormalize,
    depth_preprocess_module,
    rgb_preprocess_module,
)
from di2_trl.modules.fusion import GatedFusion, ModalityDropout, VisualTokens, VisualTokensModule, fusion_module
from di2_trl.modules.head import ActionHead, RecurrentActionHead, TrainActionHead, head_input_module, pool_module
from di2_trl.modules.perceiver import PerceiverResampler, perceiver_module
from di2_trl.modules.text import HashedTextEncoder, MiniLMTextEncoder, TextModule, make_text_encoder, text_module
from di2_trl.modules.vit import ViT, load_vit_weights, make_vit, vit_module

__all__ = [
    "ActionHead", "CodebookConfig", "CodebookModule", "TextModule", "contracts", "text_module",
    "DCM", "DCMConfig", "DepthAwareCodebook", "DepthPreprocess", "FusionConfig",
    "GatedFusion", "HashedTextEncoder", "HeadConfig", "MLPCompletion", "MiniLMTextEncoder", "ModalityDropout",
    "ModelConfig", "PerceiverConfig", "PerceiverResampler", "PreprocessConfig", "RGBNormalize",
    "RecurrentActionHead", "TextConfig", "TrainActionHead", "ViT", "ViTConfig", "VisualTokens",
    "VisualTokensModule", "codebook_module", "dcm_module", "depth_preprocess_module", "fusion_module",
    "head_input_module", "load_vit_weights", "make_text_encoder", "make_vit", "perceiver_module", "pool_module",
    "release_config", "rgb_preprocess_module", "tiny_config", "vit_module",
]
