"""slip_core: the pure-Python heart of slip-stack (never imports rclpy).

Modules, one per concept: params, failures, dynamics, maps, analysis, reference,
surrogates, training, controllers, deadbeat, evaluation, bags, cli.
"""

__version__ = "0.1.0"
