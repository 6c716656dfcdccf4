# @package task
# Validate one split and log its statistics (people per image, box sizes, pelvis-ground displacement).
name: inspect_data
fn: synloc_exp.tasks.inspect_data.run
split: ${split}
check_images: sample
num_image_checks: 16
