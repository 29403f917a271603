"""skelmorph: subject-specific, animatable skeleton models from generic templates."""

from .model import Frame, Joint, JointLimits, Surface, Template, TemplateError

__version__ = "0.1.0"

__all__ = ["Frame", "Joint", "JointLimits", "Surface", "Template", "TemplateError", "__version__"]
