"""The human model: skeleton data, anthropometric scaling, kinematics."""

from .anthropometry import Anthropometry, scale_skeleton
from .kinematics import Kinematics, forward_kinematics, whole_body_com
from .skeleton import FOOT_POINT_NAMES, ModelError, Skeleton, load_skeleton

__all__ = ["Anthropometry", "FOOT_POINT_NAMES", "Kinematics", "ModelError", "Skeleton",
           "forward_kinematics", "load_skeleton", "scale_skeleton", "whole_body_com"]
