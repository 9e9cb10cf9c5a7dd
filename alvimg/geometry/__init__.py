"""Two-view geometry of unit bearings: the models RANSAC fits and the tests they share.

- :mod:`~alvimg.geometry.ransac`: batched adaptive RANSAC and its sampling;
- :mod:`~alvimg.geometry.rotation`: pure rotations (Kabsch) and yaw;
- :mod:`~alvimg.geometry.essential`: essential matrices (8-point) and their decomposition;
- :mod:`~alvimg.geometry.cheirality`: the "in front of both views" test;
- :mod:`~alvimg.geometry.two_point`: the two-point translation model (known rotation);
- :mod:`~alvimg.geometry.translation`: the compass-guided estimate
  (:func:`~alvimg.geometry.translation.estimate_guided`);
- :mod:`~alvimg.geometry.settings`: :class:`AlignSettings`;
- :mod:`~alvimg.geometry.estimate`: the unguided rotation estimate
  (:func:`~alvimg.geometry.estimate.estimate_rotation`) and :class:`RotationEstimate`.

Every function takes bearings, never images or files.
"""
