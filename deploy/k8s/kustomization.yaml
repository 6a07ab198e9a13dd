# kubectl apply -k deploy/k8s   (into the current namespace; add `namespace:` here to pin one)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - pvc.yaml
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - hpa.yaml
  - prometheus-adapter.yaml
