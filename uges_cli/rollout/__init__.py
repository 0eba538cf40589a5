"""Running policies in envs: collection, evaluation, demonstrations and videos.

* ``core``: the one rollout loop (per-episode seeds, one or several envs, episodes in index order).
* ``evaluation``: a policy's returns and success rate over fixed evaluation seeds.
* ``policies``: the collection policies (``random``, ``scripted``, ``human-model``, ``soa``, ``expert``).
* ``teleop``: the pygame recorder of human demonstrations (``uges collect --policy human``).
* ``video``: MP4 or GIF of a policy's episode, both views and the numbers on screen.
"""
