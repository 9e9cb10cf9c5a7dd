"""The pair stage: descriptor matches of two views, verified by a rotation model, cached.

- :mod:`~alvimg.pairs.matching`: nearest neighbours and the ratio test (:class:`MatchSettings`);
- :mod:`~alvimg.pairs.verify`: :func:`match_and_verify`, its passes and their rules;
- :mod:`~alvimg.pairs.decide`: compass or images, the named rules;
- :mod:`~alvimg.pairs.both`: ``--align both``, the alignment over the pair graph;
- :mod:`~alvimg.pairs.rotation_average`: every capture's heading from the pair rotations;
- :mod:`~alvimg.pairs.cache`: :class:`PairMatches`, :class:`PairStore` (one run's pairs,
  read home-first through ``oriented(home, current)``) and the on-disk :class:`PairCache`;
- :mod:`~alvimg.pairs.pipeline`: features and pairs of a dataset on one worker pool, and the
  arrays a :class:`~alvimg.homing.PairSet` holds.
"""
