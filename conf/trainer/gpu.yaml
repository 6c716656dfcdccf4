defaults: [default]
accelerator: gpu
devices: 1
# bf16-mixed where the GPU computes in bfloat16, else 16-mixed; resolved into the stage key (another model).
precision: ${synloc_precision:}
