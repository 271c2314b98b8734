# buf (https://buf.build) settings for the ope.v1 API: `buf lint proto` and
# `buf breaking proto --against '.git#tag=vX.Y.Z,subdir=proto'`, both run by .ci/run.
version: v2
lint:
  use:
    - STANDARD
  except:
    # Get, Create and Cancel return the resource itself (Dataset, Job, Evaluation, Model) and
    # several RPCs share it, as Google's API design guide asks (AIP-131, AIP-133, AIP-136),
    # instead of a wrapper message per RPC; the remote-policy stream names its messages for what
    # they carry. buf's documentation lists these three rules as the ones to drop for that style.
    - RPC_REQUEST_RESPONSE_UNIQUE
    - RPC_REQUEST_STANDARD_NAME
    - RPC_RESPONSE_STANDARD_NAME
breaking:
  use:
    - FILE
