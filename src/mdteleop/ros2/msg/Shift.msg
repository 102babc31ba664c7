# MDT displacement and rendering of the operator station, one sample (paper Eqs. 1, 3-4).

std_msgs/Header header
float64 trial_time        # [s] since the trial began (NaN before)
float64 sigma             # shift of the rendered plane along its normal [m]
float64 plane_offset      # rendered plane offset d - sigma [m]
float64 stiffness         # stiffness rendered [N/m]
float64 penetration       # master penetration into the rendered plane [m]
float64 model_jump        # force change caused by a model update [N]
float64 master_height     # master position along z [m]
float64 slave_height      # slave position along z as last reported [m]
bool video_contact        # the newest frame shows contact
