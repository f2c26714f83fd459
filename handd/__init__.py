"""handd: speak to a prosthetic hand.

The package reads like the pipeline: capture -> trigger -> features -> classifier -> gestures ->
controller -> actuator, with the control socket, sd_notify and logging beside it.
"""

__version__ = "0.1.0"
