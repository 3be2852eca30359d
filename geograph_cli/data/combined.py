"""Several prepared datasets read as one, for training on (say) real photos and a synthetic city;
a dataset narrowed to some of its classes.

Image and scene ids of dataset k get the prefix ``k:`` (two datasets may both hold an
``img0``), image paths become absolute (the datasets live in different folders), and the
classes are the sorted union of theirs, the order ``geograph prepare`` gives one dataset.
One dataset comes back as it is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from geograph_cli.data.index import PreparedDataset
from geograph_cli.data.records import SceneRecord


def combine_datasets(datasets: Sequence[PreparedDataset]) -> PreparedDataset:
    """One PreparedDataset holding every camera, annotation and scene of ``datasets``."""
    if not datasets:
        raise ValueError("combine_datasets needs at least one dataset")
    if len(datasets) == 1:
        return datasets[0]
    cameras, annotations, scenes = {}, {}, []
    for k, dataset in enumerate(datasets):
        prefix = f"{k}:"
        for image_id, camera in dataset.cameras.items():
            new_id = prefix + image_id
            cameras[new_id] = replace(camera, image_id=new_id,
                                      image_path=str(dataset.image_path(image_id)))
            annotations[new_id] = [replace(a, image_id=new_id)
                                   for a in dataset.annotations.get(image_id, [])]
        scenes += [SceneRecord(prefix + s.scene_id, [prefix + i for i in s.image_ids],
                               s.split, s.source) for s in dataset.scenes]
    classes = sorted({c for d in datasets for c in d.classes})
    meta = {"combined_from": ", ".join(str(d.root) for d in datasets)}
    return PreparedDataset(root=datasets[0].root, cameras=cameras, annotations=annotations,
                           scenes=scenes, classes=classes, meta=meta)


def keep_classes(dataset: PreparedDataset, classes: Sequence[str]) -> PreparedDataset:
    """The dataset with only the annotations of ``classes`` (objects of the other classes
    become background to a model trained on it)."""
    wanted = set(classes)
    annotations = {i: [a for a in anns if a.class_name in wanted]
                   for i, anns in dataset.annotations.items()}
    return replace(dataset, annotations=annotations,
                   classes=[c for c in dataset.classes if c in wanted])
