"""``fep inspect``: the episodes of a bag (sentence, frames, duration, success, seed)."""

import numpy as np

from fep_sim_bridge.bags import bag_summary, deserialize, pair_episodes, parse_marker, read_raw
from fep_sim_bridge.bags import TOPIC_TYPES

IMAGE_TOPIC = '/camera/image_raw'
EPISODE_TOPIC = '/task/episode'


def inspect_bag(path, image_topic=IMAGE_TOPIC, episode_topic=EPISODE_TOPIC):
    """Return a JSON-ready dict: the bag's topics, completeness and episodes.

    Each episode: index, sentence, frames (camera messages between its markers), duration (s,
    start marker to end marker), success, seed, complete (False if the bag ends before its end
    marker: then frames and duration run to the bag's last message).
    """
    summary = bag_summary(path)
    markers, image_t = [], []
    for m in read_raw(path, [image_topic, episode_topic]):
        if m.topic == image_topic:
            image_t.append(m.t_ns)
        elif m.msgtype == TOPIC_TYPES[EPISODE_TOPIC]:
            marker = parse_marker(deserialize(m.data, m.msgtype).data)
            if marker is not None:
                markers.append((m.t_ns, marker))
    image_t = np.sort(np.asarray(image_t, dtype=np.int64))
    episodes = []
    for k, ep in enumerate(pair_episodes(markers)):
        t_end = ep.t_end if ep.complete else (summary['end_ns'] or ep.t_start)
        frames = int(np.searchsorted(image_t, t_end, 'right')
                     - np.searchsorted(image_t, ep.t_start, 'left'))
        episodes.append({'index': k, 'sentence': ep.sentence, 'frames': frames,
                         'duration_s': round((t_end - ep.t_start) / 1e9, 3),
                         'success': ep.success, 'seed': ep.start.get('seed'),
                         'complete': ep.complete})
    return {'bag': str(path), 'complete': summary['complete'], 'error': summary['error'],
            'topics': summary['topics'], 'episodes': episodes,
            'successes': sum(e['success'] for e in episodes)}


def format_report(info):
    """Return ``inspect_bag``'s result as a human-readable table."""
    state = 'complete' if info['complete'] else f'cut off or unfinished ({info["error"]})'
    lines = [f'bag: {info["bag"]} ({state})', 'topics:']
    for topic, t in sorted(info['topics'].items()):
        lines.append(f'  {topic}  {t["type"]}  {t["count"]} messages')
    eps = info['episodes']
    lines.append(f'episodes: {len(eps)}, successful: {info["successes"]}')
    if eps:
        width = max(len(str(e['sentence'])) for e in eps)
        lines.append(f'  {"#":>4}  {"sentence":<{width}}  frames  duration  success  seed')
        for e in eps:
            ok = 'yes' if e['success'] else ('no' if e['complete'] else 'unfinished')
            lines.append(f'  {e["index"]:>4}  {str(e["sentence"]):<{width}}  {e["frames"]:>6}  '
                         f'{e["duration_s"]:>7.2f}s  {ok:<7}  {e["seed"]}')
    return '\n'.join(lines)
