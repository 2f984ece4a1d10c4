"""The companion computer: the estimator (particle filter), the control policies and the service that
speaks MAVLink to the vehicle (``dualnav-companion``). It never imports ``sim``."""
