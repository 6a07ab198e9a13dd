# The model volume: the checkpoint directory (config.json, *.safetensors, tokenizer files) and,
# optionally, the LoRA adapter, copied in once and mounted read-only by every replica. ReadOnlyMany
# needs a storage class that offers it (NFS, CephFS, a cloud file store); docs/deploy.md shows how
# to fill it and the hostPath alternative.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: echovla-models
  labels:
    app.kubernetes.io/name: echovla
spec:
  accessModes:
    - ReadOnlyMany
  resources:
    requests:
      # The thinker of Qwen2.5-Omni-3B is 9.4 GB in bf16 (docs/deploy.md), the full checkpoint with
      # its talker more; room for a LoRA and a second checkpoint during an upgrade.
      storage: 40Gi
  # storageClassName: nfs-client
