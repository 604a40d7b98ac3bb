"""YOLO datasets of captured frames: writing (``writer``), checking (``check``), AQR curation
(``curate``), statistics (``stats``) and contact sheets (``preview``).

A dataset folder is Ultralytics' YOLO layout plus an index of every frame::

    data.yaml                  path, train: images/train, val: images/val, names
    images/{train,val}/ID.jpg  the frames that have pixels
    labels/{train,val}/ID.txt  one ``class cx cy w h`` line per box (empty: background)
    index.jsonl                one JSON line per frame: split, pose, source, AQR, boxes, ...
"""
