# guard slurm on a real single-node Slurm cluster started on localhost (scripts/slurm_local.sh).
# Skipped (exit 77) without slurm-wlm/munge or root.
add_test(NAME Slurm.ArraysMergeResumeAndSearchUnitsOnALocalCluster
         COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/slurm_cluster.sh $<TARGET_FILE:guard_cli>)
set_tests_properties(Slurm.ArraysMergeResumeAndSearchUnitsOnALocalCluster PROPERTIES
                     LABELS slurm TIMEOUT 900 SKIP_RETURN_CODE 77 RUN_SERIAL TRUE)
