"""navigator: contact-aware autonomous navigation of passive guidewires and catheters."""

__version__ = "0.1.0"
