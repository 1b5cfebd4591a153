"""rosbag2-compatible MCAP bags (the layout ``ros2 bag`` and Foxglove read), written and read without rosbag2.

:mod:`~femtrack_ros.bag.metadata` describes the layout (and holds the message
types, QoS and metadata records), :mod:`~femtrack_ros.bag.writer` writes a bag,
:mod:`~femtrack_ros.bag.reader` reads one, :mod:`~femtrack_ros.bag.reindex` repairs one whose writer
was killed. Import from here::

    from femtrack_ros.bag import BagReader, BagWriter, BagError
"""

from femtrack_ros.bag.metadata import (MCAP_MAGIC, BagError, BagInfo, BagMessage, TopicInfo, TopicSummary,
                                       message_class, message_definition, playback_qos, qos_profiles_from_yaml,
                                       qos_profiles_to_yaml, subscription_qos_for_publishers, type_description_hash,
                                       type_name_of)
from femtrack_ros.bag.reader import BagReader
from femtrack_ros.bag.reindex import ReindexResult, reindex_bag
from femtrack_ros.bag.writer import BagWriter

__all__ = ["MCAP_MAGIC", "BagError", "BagInfo", "BagMessage", "BagReader", "BagWriter", "ReindexResult", "TopicInfo",
           "TopicSummary", "reindex_bag",
           "message_class", "message_definition", "playback_qos", "qos_profiles_from_yaml", "qos_profiles_to_yaml",
           "subscription_qos_for_publishers", "type_description_hash", "type_name_of"]
