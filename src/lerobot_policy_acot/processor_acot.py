"""`make_acot_pre_post_processors`: LeRobot's own processor steps around the acot policy.

    preprocessor:  rename (none) -> add batch dim -> device -> normalize state and actions
    postprocessor: un-normalize actions -> cpu

Normalization is LeRobot's NormalizerProcessorStep with the dataset's statistics, in the mode of the config's
`normalization_mapping` (z-score for ACoT models, quantiles for pi0.5, as `acot train`), with acot's epsilon
(1e-6, `acot.data.transforms.Normalizer`), so a state normalizes to what acot's own policy computes. Images stay
as they are (identity); the policy resizes and scales them itself, as acot's InputTransform does.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
    UnnormalizerProcessorStep,
    make_policy_processor_pipelines,
)

from .configuration_acot import ACoTConfig

# acot.data.transforms.Normalizer: (x - mean) / (std + 1e-6), 2 (x - q01) / (q99 - q01 + 1e-6) - 1.
NORM_EPS = 1e-6


Preprocessor = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]]
Postprocessor = PolicyProcessorPipeline[PolicyAction, PolicyAction]


def make_acot_pre_post_processors(
    config: ACoTConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> tuple[Preprocessor, Postprocessor]:
    features = {**config.input_features, **config.output_features}
    input_steps = [
        RenameObservationsProcessorStep(rename_map={}),
        AddBatchDimensionProcessorStep(),
        DeviceProcessorStep(device=config.device),
        NormalizerProcessorStep(
            features=features, norm_map=config.normalization_mapping, stats=dataset_stats, eps=NORM_EPS
        ),  # fmt: skip
    ]
    output_steps = [
        UnnormalizerProcessorStep(
            features=config.output_features, norm_map=config.normalization_mapping, stats=dataset_stats, eps=NORM_EPS
        ),  # fmt: skip
        DeviceProcessorStep(device="cpu"),
    ]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
