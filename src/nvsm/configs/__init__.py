"""The typed configuration classes, torch-free: each module here imports only the standard library
and :mod:`nvsm.settings`, so that ``nvsm --help`` (whose options are built from these classes) and
tools that read or write run files start without torch.

* :class:`~nvsm.configs.train.TrainConfig`: a pose model's training (``nvsm train``);
* :class:`~nvsm.configs.nvsm.NVSMConfig`: NVSM's pseudo-labels and EM (``--method nvsm``);
* :class:`~nvsm.configs.classifier.ClassifierConfig`: the classification baselines (``nvsm bench``);
* :class:`~nvsm.configs.pose.PoseConfig`: render-and-compare (``nvsm eval``, ``nvsm predict``);
* :class:`~nvsm.configs.detect.DetectConfig`: the detector of ``--detect`` and ``nvsm serve``;
* :class:`~nvsm.configs.serve.ServeConfig`: where ``nvsm serve`` listens;
* :class:`~nvsm.configs.synth.SynthConfig`: the rendered benchmark (``nvsm data synth``);
* :class:`~nvsm.configs.demo.DemoSettings`: ``nvsm demo``'s run settings;
* :class:`~nvsm.configs.kitti_protocol.ProtocolSettings`: ``nvsm kitti-protocol``'s run settings;
* :mod:`nvsm.configs.model`, :mod:`nvsm.configs.kitti_protocol`, :mod:`nvsm.configs.launch`,
  :mod:`nvsm.configs.demo`: the choices, profiles and default folders these and the commands
  validate against.

Each class is also importable from the module that uses it (:mod:`nvsm.train`, :mod:`nvsm.nvsm`,
:mod:`nvsm.baselines.classification`, :mod:`nvsm.pose`, :mod:`nvsm.detect`, :mod:`nvsm.app`,
:mod:`nvsm.data.synth`).
A whole run file is :class:`nvsm.config.RunConfig`. The folders ``bench/`` and ``presets/`` beside
these modules hold the shipped bench profiles and run presets (YAML).
"""

from nvsm.configs.classifier import ClassifierConfig
from nvsm.configs.demo import DemoSettings
from nvsm.configs.detect import DetectConfig
from nvsm.configs.kitti_protocol import ProtocolSettings
from nvsm.configs.nvsm import NVSMConfig
from nvsm.configs.pose import PoseConfig
from nvsm.configs.serve import ServeConfig
from nvsm.configs.synth import SynthConfig
from nvsm.configs.train import TrainConfig

__all__ = [
    "ClassifierConfig",
    "DemoSettings",
    "DetectConfig",
    "NVSMConfig",
    "PoseConfig",
    "ProtocolSettings",
    "ServeConfig",
    "SynthConfig",
    "TrainConfig",
]
