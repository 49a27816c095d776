"""Read a bag's MCAP file with the mcap library alone (independent of rosbags)."""
import pathlib


def mcap_messages(path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    (mcap_file,) = pathlib.Path(path).glob('*.mcap')
    with open(mcap_file, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        return [(schema.name, channel.topic, message.log_time, decoded)
                for schema, channel, message, decoded in reader.iter_decoded_messages()]
