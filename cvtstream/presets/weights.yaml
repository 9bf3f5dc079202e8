# Named CVTNet weights for `--weights NAME` (cvtstream.models.registry).
#
# file: the file name kept in the user's weights folder ($CVTSTREAM_CACHE/weights, default
#   ~/.cache/cvtstream/weights); `cvtstream weights add NAME FILE` puts it there.
# sha256: the file's expected hash; null where it is not known to cvtstream (the authors host
#   the file off-site): then the hash recorded when the file was added is the one checked.
# source: where the file comes from. preset: the projection it was trained with (used when
#   no --preset is given).

cvtnet-nclt-released:
  file: pretrained_model.pth.tar
  sha256: null
  source: "the CVTNet authors' release for NCLT (BIT-MJY/CVTNet, README: pretrained_model.pth.tar)"
  preset: official-nclt
