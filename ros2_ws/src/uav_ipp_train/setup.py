from glob import glob

from setuptools import find_packages, setup

package_name = 'uav_ipp_train'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={'uav_ipp_train.bringup': ['fastdds_loopback.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='uav-ipp maintainers',
    maintainer_email='maintainers@uav-ipp.dev',
    description=' '.join(open('package.xml').read().split('<description>')[1].split('</description>')[0].split()),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            # learning/
            'train = uav_ipp_train.learning.train_cli:main',
            'evaluate = uav_ipp_train.learning.evaluate_cli:main',
            'experiments = uav_ipp_train.learning.experiments_cli:main',
            'recipe_table = uav_ipp_train.learning.recipe_table_cli:main',
            'train_offline = uav_ipp_train.learning.train_offline_cli:main',
            'trainer = uav_ipp_train.learning.trainer_node:main',
            # adr/
            'collect_maps = uav_ipp_train.adr.collect_maps_cli:main',
            'fit_encoder = uav_ipp_train.adr.fit_encoder_cli:main',
            'select_encoder = uav_ipp_train.adr.select_encoder_cli:main',
            # data/
            'record = uav_ipp_train.data.bag_recorder_node:main',
            'play = uav_ipp_train.data.bag_player_node:main',
            'analyze = uav_ipp_train.data.analyze_cli:main',
            'collector = uav_ipp_train.data.collector_node:main',
            # bringup/
            'mission = uav_ipp_train.bringup.mission_cli:main',
            'sros2_policy = uav_ipp_train.bringup.sros2_policy_cli:main',
        ],
    },
)
