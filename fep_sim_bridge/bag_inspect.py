"""``fep inspect``: the episodes of a bag (sentence, frames, duration, success, seed)."""

import numpy as np

from fep_language_robot.core.episode import parse_marker
from fep_sim_bridge.bags import (EPISODE_TOPIC, IMAGE_TOPIC, JOINT_TOPIC, TOPIC_TYPES, bag_summary,
                                 deserialize, frame_times, header_stamp_ns, pair_episodes,
                                 read_raw, stamped)


def inspect_bag(path, image_topic=IMAGE_TOPIC, episode_topic=EPISODE_TOPIC,
                joint_topic=JOINT_TOPIC):
    """Return a JSON-ready dict: the bag's topics, completeness, damage and episodes.

    Each episode: index, sentence, frames (camera messages between its markers), joint_states
    (messages on the joint topic between them), duration (s, start marker to end marker; all
    three on the episode clock of ``bags.stamped``), success, seed, complete (False if the bag
    ends before its end marker: then frames and duration run to the bag's last message),
    damaged (it overlaps a part of the bag that could not be read).  ``problems`` lists every
    skipped part; ``messages`` counts the messages read.
    """
    summary = bag_summary(path)
    report = summary['report']
    markers, image_t, joint_t = [], ([], []), ([], [])
    for m in read_raw(path, [image_topic, episode_topic, joint_topic]):
        if m.topic in (image_topic, joint_topic):
            times = image_t if m.topic == image_topic else joint_t
            times[0].append(m.t_ns)
            times[1].append(header_stamp_ns(m.data))
        elif m.msgtype == TOPIC_TYPES[EPISODE_TOPIC]:
            marker = parse_marker(deserialize(m.data, m.msgtype).data)
            if marker is not None:
                markers.append((m.t_ns, marker))
    use_stamps = stamped(markers)
    image_t = np.sort(frame_times(*image_t, use_stamps))
    joint_t = np.sort(frame_times(*joint_t, use_stamps))
    last_ns = summary['end_ns']     # where a cut-off episode ends
    if use_stamps and (len(image_t) or len(joint_t)):
        last_ns = int(max(t[-1] for t in (image_t, joint_t) if len(t)))
    episodes = []
    for k, ep in enumerate(pair_episodes(markers)):
        t_end = ep.t_end if ep.complete else (last_ns or ep.t_start)
        episodes.append({'index': k, 'sentence': ep.sentence,
                         'frames': _count(image_t, ep.t_start, t_end),
                         'joint_states': _count(joint_t, ep.t_start, t_end),
                         'duration_s': round((t_end - ep.t_start) / 1e9, 3),
                         'success': ep.success, 'seed': ep.start.get('seed'),
                         'complete': ep.complete,
                         'damaged': overlaps(report['lost_ranges'], ep.t_start, t_end)})
    return {'bag': str(path), 'complete': summary['complete'], 'error': summary['error'],
            'damaged': report['damaged'], 'problems': report['problems'],
            'messages': sum(t['count'] for t in summary['topics'].values()),
            'messages_lost': report['messages_lost'], 'chunks_read': report['chunks_read'],
            'chunks_bad': report['chunks_bad'], 'topics': summary['topics'],
            'episodes': episodes, 'successes': sum(e['success'] for e in episodes)}


def _count(times, t0, t1):
    return int(np.searchsorted(times, t1, 'right') - np.searchsorted(times, t0, 'left'))


def overlaps(ranges, t0, t1):
    """Whether [t0, t1] meets one of the bag-time ``ranges`` [(a, b)] of a bag's lost parts."""
    return any(a <= t1 and t0 <= b for a, b in ranges)


def format_report(info):
    """Return ``inspect_bag``'s result as a human-readable table."""
    if info['complete']:
        state = 'complete'
    elif info['damaged']:
        state = (f'damaged: {info["messages"]} messages read from {info["chunks_read"]} chunks, '
                 f'{info["chunks_bad"]} chunks and at least {info["messages_lost"]} messages '
                 'lost')
    else:
        state = f'unfinished: {info["error"]}'
    lines = [f'bag: {info["bag"]} ({state})']
    lines += [f'  skipped: {p}' for p in info['problems']]
    lines.append('topics:')
    for topic, t in sorted(info['topics'].items()):
        lines.append(f'  {topic}  {t["type"]}  {t["count"]} messages')
    eps = info['episodes']
    lines.append(f'episodes: {len(eps)}, successful: {info["successes"]}')
    if eps:
        width = max(len(str(e['sentence'])) for e in eps)
        lines.append(f'  {"#":>4}  {"sentence":<{width}}  frames  joints  duration  success  '
                     'seed')
        for e in eps:
            ok = 'yes' if e['success'] else ('no' if e['complete'] else 'unfinished')
            lines.append(f'  {e["index"]:>4}  {str(e["sentence"]):<{width}}  {e["frames"]:>6}  '
                         f'{e["joint_states"]:>6}  {e["duration_s"]:>7.2f}s  {ok:<7}  '
                         f'{e["seed"]}' + ('  (damaged)' if e['damaged'] else ''))
    return '\n'.join(lines)
