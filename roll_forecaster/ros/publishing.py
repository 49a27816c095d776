"""
The node's forecast outputs: their publishers, and one tick's numbers written and sent.

``ForecastOutputs`` creates the publishers of ``<forecast_topic>`` (Float64MultiArray, the p
forecast values), ``<forecast_topic>/trajectory`` (the stamped JointTrajectory),
``<forecast_topic>/interval`` (2p bounds), ``<forecast_topic>/exceedance`` (per roll limit L, the
p probabilities P(|roll| > L) per step, then P(|roll| <= L at every step): limits x (p + 1)),
``<forecast_topic>/exceedance_limits`` (latched: the limits L [rad] of those rows, in their
order, sent at activation and at every change of ``roll_limits``, before the next forecast) and
``<forecast_topic>/expert_weights`` (adaptive: the mixture's weights, experts x p). Their
messages are serialized once (``roll_forecaster.ros.outputs``, again once the inputs are chosen
and the experts' count is known); ``publish`` writes one tick's numbers into the bytes and sends
them. An output nobody subscribes to is not built.
"""

from roll_forecaster.ros import outputs
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory


class ForecastOutputs:
    """The publishers of the forecaster's outputs and their pre-serialized messages."""

    def __init__(self, publisher, forecast_topic, forecaster, publish_trajectory):
        """Create the publishers with ``publisher(message_type, topic, latched)``; the messages."""
        fc = self.forecaster = forecaster
        self.p, self.dt_ns = fc.p, round(fc.dt * 1e9)
        self.publish_trajectory = publish_trajectory
        self.forecast_pub = publisher(Float64MultiArray, forecast_topic)
        self.trajectory_pub = publisher(JointTrajectory, forecast_topic + '/trajectory')
        # The band and the probabilities come once enough whole-horizon errors have matured
        # (the band from the first forecast where the model carries a calibration).
        self.interval_pub = publisher(Float64MultiArray, forecast_topic + '/interval')
        self.exceedance_pub = publisher(Float64MultiArray, forecast_topic + '/exceedance')
        self.limits_pub = publisher(Float64MultiArray, forecast_topic + '/exceedance_limits',
                                    latched=True)
        self.weights_pub = None
        if fc.adaptive:
            self.weights_pub = publisher(Float64MultiArray, forecast_topic + '/expert_weights')
        self.make_messages()

    def make_messages(self):
        """Serialize the output messages once; each tick only writes its numbers into them."""
        p, experts = self.p, max(len(self.forecaster.names), 1)
        self.forecast_out = outputs.float64_array([('horizon', p, p)], p)
        self.interval_out = outputs.float64_array(
            [('bound', 2, 2 * p), ('horizon', p, p)], 2 * p)
        limits = len(self.forecaster.settings.roll_limits)
        self.exceedance_out = outputs.float64_array(
            [('limit', limits, limits * (p + 1)), ('horizon', p + 1, p + 1)], limits * (p + 1))
        self.weights_out = outputs.float64_array(
            [('expert', experts, experts * p), ('horizon', p, p)], experts * p)
        self.trajectory_out = outputs.trajectory('roll', 'base_link', self.dt_ns, p)

    def publish_limits(self):
        """Send the limits [rad] of the exceedance rows on the latched topic (while active)."""
        limits = [float(limit) for limit in self.forecaster.settings.roll_limits]
        message = Float64MultiArray(data=limits)
        message.layout.dim = [MultiArrayDimension(label='limit', size=len(limits),
                                                  stride=len(limits))]
        self.limits_pub.publish(message)

    def publish(self, tick, roll):
        """Publish the forecast ``roll`` of ``tick`` on every output somebody subscribes to."""
        # An output nobody subscribes to is not built (a consumer typically takes one form).
        if self.forecast_pub.get_subscription_count():
            self.forecast_out.values[:] = roll
            self.forecast_pub.publish(self.forecast_out.serialized())
        if self.interval_pub.get_subscription_count():
            bounds = self.forecaster.interval()  # None before the band has a source
            if bounds is not None:
                self.interval_out.values[:self.p], self.interval_out.values[self.p:] = bounds
                self.interval_pub.publish(self.interval_out.serialized())
        if self.exceedance_pub.get_subscription_count():
            probabilities = self.forecaster.exceedance()  # None before the distribution serves
            if probabilities is not None:
                self.exceedance_out.values[:] = probabilities
                self.exceedance_pub.publish(self.exceedance_out.serialized())
        if self.publish_trajectory and self.trajectory_pub.get_subscription_count():
            self.trajectory_out.set_stamp(*divmod(tick * self.dt_ns, 10**9))
            self.trajectory_out.values[:] = roll
            self.trajectory_pub.publish(self.trajectory_out.serialized())
        if self.weights_pub is not None and self.weights_pub.get_subscription_count():
            self.weights_out.values[:] = self.forecaster.expert_weights().ravel()
            self.weights_pub.publish(self.weights_out.serialized())
