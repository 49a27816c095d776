"""
The replay's start: hold the first message back until the played topics' subscribers match.

What is published before a subscriber's match is made is lost to it. ``wait_for_subscribers``
waits, bounded, until every played topic with a subscription that can match its publisher
(same type, compatible QoS) is matched and has stayed so a moment, giving the graph itself time
at start-up to show a subscriber that runs already; it returns the one line ``replay`` prints
on stderr about the wait.
"""

import time

import rclpy
from rclpy.qos import qos_check_compatible, QoSCompatibility

SETTLE = 0.5  # s the subscribers stay matched before the first message
GRAPH_WINDOW = 4.0  # s from start-up the default wait gives the graph to show a subscriber
WAIT_POLL = 0.02  # s between looks at the graph and the matches while waiting


def _graph_subscribers(node, publisher, msgtype):
    """
    Count the graph's subscriptions on ``publisher``'s topic: (can match it, cannot).

    One that cannot match (another type, or a QoS incompatible with the recorded one, e.g. a
    reliable reader of a best-effort topic) is never waited for: it would hold the start back
    to the bound.
    """
    matchable = other = 0
    offered = publisher.qos_profile  # as asked for: 0 stands for a default (e.g. no deadline)
    for info in node.get_publishers_info_by_topic(publisher.topic_name):
        if (info.node_name, info.node_namespace) == (node.get_name(), node.get_namespace()):
            offered = info.qos_profile  # as the graph reports it, the defaults resolved
    for info in node.get_subscriptions_info_by_topic(publisher.topic_name):
        compatibility, _ = qos_check_compatible(offered, info.qos_profile)
        if info.topic_type == msgtype and compatibility != QoSCompatibility.ERROR:
            matchable += 1
        else:
            other += 1
    return matchable, other


def wait_for_subscribers(node, played, bound, every_topic, started):
    """
    Hold the first message back until the played topics' subscribers are matched; return a line.

    ``played`` is ``(topic, publisher, msgtype, recorded)`` per played topic (``recorded``: a
    bag topic, not ``/clock``). A topic is waited for when the graph shows a subscription that
    can match its publisher (same type, compatible QoS), or, with ``every_topic`` (an explicit
    ``--wait-for-subscribers S``, for a node started at the same time that will subscribe to
    them), when it is a recorded topic; ``/clock`` is waited for only when it is subscribed. A
    topic is matched when its publisher's own ``get_subscription_count()`` (the match made on the
    publisher's side, which the graph alone does not tell) reaches the graph's count of its
    matchable subscriptions (at least one). The wait ends once every waited-for topic has stayed
    matched for ``SETTLE`` seconds (the subscribers' side of the match is not visible here and
    needs its moment too; a subscriber that appears meanwhile restarts it), or at ``bound``
    seconds, whichever comes first.

    The graph itself needs time at start-up, and more than one might think: a new DDS participant
    often learns of one that runs already only when that one next announces itself, every 3 s
    with Fast DDS's defaults (measured here, loopback, rmw_fastrtps_cpp, about 50 starts against
    a running subscriber: its subscriptions were in the graph 0.4-0.9 s after start-up in about
    half the starts, and only at its next announcement, up to 3.1 s after, in the rest; one
    announcing every 0.5 s was found within 0.9 s every time). So when the graph shows no
    subscriber of a played topic, the default wait goes on until one appears or ``GRAPH_WINDOW``
    has passed since ``started`` (when the participant was created), then ends. The window is
    4 s, one announcement period and a second's margin for a loaded machine (the tests' own
    subscriber is found about 2.9 s after start-up in most starts), not the 1 s that would make
    a replay with nobody subscribing start sooner: a 1 s window misses a node that runs already
    in about half the starts, and that node then loses its first seconds of data, the very loss
    this wait is for. A replay with nobody subscribing starts about 3.8 s after its wait began
    instead of the bound's 5 s; ``--wait-for-subscribers 0`` starts at once. With
    ``every_topic`` the window plays no part: the recorded topics are waited for up to the bound
    whatever the graph shows, as that option always did.

    The line (one, for stderr) says what was waited for and how long, which topics were still
    unmatched when the bound was reached, and which subscribed topics were not waited for
    because their subscribers cannot match. ``None`` if ROS was shut down meanwhile.
    """
    begin = time.monotonic()
    settled_since = None
    while rclpy.ok():
        now = time.monotonic()
        waited, unmatched, unmatchable = [], [], []
        for topic, publisher, msgtype, recorded in played:
            matchable, other = _graph_subscribers(node, publisher, msgtype)
            if matchable or (every_topic and recorded):
                waited.append(topic)
                if publisher.get_subscription_count() < max(matchable, 1):
                    unmatched.append(topic)
            elif other:
                unmatchable.append(topic)
        if waited and not unmatched:
            settled_since = now if settled_since is None else settled_since
            if now - settled_since >= SETTLE:
                break
        else:
            settled_since = None
            if not waited and now - started >= min(GRAPH_WINDOW, bound):
                break
        if now - begin >= bound:
            break
        time.sleep(WAIT_POLL)
    else:
        return None
    seconds = time.monotonic() - begin
    if waited:
        line = f'replay: waited {seconds:.2f} s for the subscribers of {", ".join(waited)}'
        if unmatched:
            line += (f'; the bound ({bound:g} s) was reached with {", ".join(unmatched)} '
                     'still unmatched')
    else:
        line = (f'replay: waited {seconds:.2f} s for nobody: no played topic has a subscriber '
                'in the graph')
    if unmatchable:
        line += (f'; not waited for: {", ".join(unmatchable)} (subscribed with another type or '
                 'an incompatible QoS)')
    return line
