"""Command-line tools around the node: bags (record, play, info), topics, offline tracking, import."""
