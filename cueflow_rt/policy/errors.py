"""Typed errors of loading and driving a policy. Each is also a ``ValueError``: the input (a
directory, a config, a call's arguments) is what is wrong, and nothing has been changed."""

from __future__ import annotations

from cueflow_rt._rust import CueflowError


class PolicyInputError(CueflowError, ValueError):
    """Base of the policy package's input errors."""


class CheckpointKindError(PolicyInputError):
    """A directory given as a base is neither a built-in base checkpoint nor a LeRobot policy."""


class CameraKeyError(PolicyInputError):
    """A dataset's or request's cameras do not match the policy's ``image_features`` keys."""


class NormalizationError(PolicyInputError):
    """A normalization mode the wrapper does not implement, or one missing its statistics."""


class FlowTimeError(PolicyInputError):
    """A flow time of a shape the wrapped model cannot take."""


class DistributedTrainingError(PolicyInputError):
    """A run under torchrun whose settings or checkpoint cannot train the processes as one: a
    global batch that does not split evenly across them, or ranks resuming at different steps."""


class ViewConfigError(PolicyInputError):
    """Policy view options that no camera can be cut to: a workspace region of interest that
    is not square whole pixels per cue patch, an unknown wrist fit, an unknown camera, or a
    corpus recorded with other views than the policy's."""


class AugmentConfigError(PolicyInputError):
    """Training-time augmentation out of range: a negative image shift or one of half the image
    or more, a colour jitter outside [0, 1), a spatial-shift negative's magnitude that is not a
    positive number of patches."""


class FlowTimeConfigError(PolicyInputError):
    """A training flow-time distribution that is not one: a low-noise share outside [0, 1]."""


class PrefixDriftError(PolicyInputError):
    """A drift of the committed prefixes in training that is negative or not finite, or one
    asked of a base trained without committed prefixes."""


class ExpertCompileError(PolicyInputError):
    """A compiled action expert asked of a base that is not the built-in one (a LeRobot policy's
    model is not ours to compile)."""


class ActionFrameError(PolicyInputError):
    """An action frame the policy does not know, a delta-frame conversion without the state the
    chunk is relative to, or a training option that leaves a delta frame nothing to be relative
    to (the state token dropped)."""
